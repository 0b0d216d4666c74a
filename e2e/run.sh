#!/usr/bin/env bash
# Browser end-to-end tests of `runcast view`: Debian's Chromium (apt) driven by the pinned
# playwright-core (npm ci). Builds the release binary unless RUNCAST_BIN is set.
set -euo pipefail
cd "$(dirname "$0")"
if [ ! -x "${CHROMIUM:-/usr/bin/chromium}" ]; then
  export DEBIAN_FRONTEND=noninteractive
  # Root installs it; others through sudo where they may.
  as_root=()
  if [ "$(id -u)" -ne 0 ] && command -v sudo >/dev/null; then as_root=(sudo -E); fi
  if ! { "${as_root[@]}" apt-get update -qq && "${as_root[@]}" apt-get install -y -qq chromium >/dev/null; }; then
    echo "e2e: Chromium is missing and could not be installed: install Debian's chromium package" \
      "(apt-get install chromium) or set CHROMIUM to a Chromium binary" >&2
    exit 1
  fi
fi
if ! command -v npm >/dev/null; then
  echo "e2e: the browser tests need Node.js 18 or newer with npm (Debian: apt-get install nodejs npm)" >&2
  exit 1
fi
if [ -z "${RUNCAST_BIN:-}" ]; then
  (cd .. && cargo build --release --bin runcast)
  export RUNCAST_BIN="${CARGO_TARGET_DIR:-$(cd .. && pwd)/target}/release/runcast"
fi
npm ci --no-audit --no-fund --silent
node --test --test-concurrency=1 view.test.mjs
