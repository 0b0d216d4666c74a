#!/usr/bin/env bash
# Browser end-to-end tests of `runcast view`: Debian's Chromium (apt) driven by the pinned
# playwright-core (npm ci). Builds the release binary unless RUNCAST_BIN is set.
set -euo pipefail
cd "$(dirname "$0")"
if [ ! -x "${CHROMIUM:-/usr/bin/chromium}" ]; then
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq
  apt-get install -y -qq chromium >/dev/null
fi
if [ -z "${RUNCAST_BIN:-}" ]; then
  (cd .. && cargo build --release --bin runcast)
  export RUNCAST_BIN="${CARGO_TARGET_DIR:-$(cd .. && pwd)/target}/release/runcast"
fi
npm ci --no-audit --no-fund --silent
node --test --test-concurrency=1 view.test.mjs
