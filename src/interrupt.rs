//! Ctrl-C handling: the first Ctrl-C sets a flag that long-running loops poll, so that they
//! stop cleanly (staged output removed, training checkpoints saved); a second one exits at once.

use std::sync::atomic::{AtomicBool, Ordering};

static INTERRUPTED: AtomicBool = AtomicBool::new(false);

/// Installs the handler (once per process; later calls do nothing).
pub fn install() {
    let _ = ctrlc::set_handler(|| {
        if INTERRUPTED.swap(true, Ordering::SeqCst) {
            std::process::exit(130);
        }
        eprintln!("\ninterrupted: finishing cleanly (Ctrl-C again to exit at once)");
    });
}

/// Whether Ctrl-C was pressed.
pub fn interrupted() -> bool {
    INTERRUPTED.load(Ordering::SeqCst)
}

/// An error if Ctrl-C was pressed.
pub fn check() -> crate::Result<()> {
    if interrupted() {
        Err(crate::Error::invalid("interrupted by Ctrl-C"))
    } else {
        Ok(())
    }
}
