//! Compositing modes on the cached runs: MIP, MinIP, average and X-ray, two transfer
//! functions, two-level rendering.
