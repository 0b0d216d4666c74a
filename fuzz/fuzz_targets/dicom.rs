#![no_main]

// The DICOM reader wraps dicom-rs (third-party code fed untrusted bytes) in `catch_unwind` and
// turns its panics into "not readable". libfuzzer-sys installs a panic hook that aborts on any
// panic, caught or not, which would report those as crashes; so this target puts the default
// hook back. A panic that escapes `io::open` is still an abort: libfuzzer-sys wraps every input
// in `catch_unwind` and aborts when it unwinds.
static HOOK: std::sync::Once = std::sync::Once::new();

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    HOOK.call_once(|| {
        let _ = std::panic::take_hook();
        std::panic::set_hook(Box::new(|info| {
            if std::env::var_os("RUNCAST_FUZZ_QUIET").is_none() {
                eprintln!("(panic, caught or not) {info}");
            }
        }));
    });
    runcast_fuzz::harness::dicom(data)
});
