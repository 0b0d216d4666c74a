#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| runcast_fuzz::harness::ws_message(data));
