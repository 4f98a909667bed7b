//! Interruption by a signal (Ctrl-C's SIGINT, SIGTERM, SIGHUP): the first one sets a flag that
//! long-running loops poll, so that they stop cleanly (staged output removed, a training run's
//! final checkpoint written), and the process then exits with the shell's convention, 128 plus
//! the signal number (130 for SIGINT, 143 for SIGTERM, 129 for SIGHUP). A second signal exits at
//! once; whatever it leaves staged is removed by the next run into the same destination.

use std::sync::atomic::{AtomicI32, Ordering};

/// The first signal received (0: none).
static RECEIVED: AtomicI32 = AtomicI32::new(0);

/// Installs the handler (once per process; later calls do nothing).
pub fn install() {
    use signal_hook::consts::{SIGHUP, SIGINT, SIGTERM};
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let Ok(mut signals) = signal_hook::iterator::Signals::new([SIGINT, SIGTERM, SIGHUP]) else {
            return;
        };
        std::thread::spawn(move || {
            for sig in signals.forever() {
                if RECEIVED
                    .compare_exchange(0, sig, Ordering::SeqCst, Ordering::SeqCst)
                    .is_err()
                {
                    std::process::exit(exit_code(sig));
                }
                eprintln!(
                    "\ninterrupted ({}): finishing cleanly (again to exit at once)",
                    name(sig)
                );
            }
        });
    });
}

/// The signal that interrupted this process, if any.
pub fn received() -> Option<i32> {
    match RECEIVED.load(Ordering::SeqCst) {
        0 => None,
        sig => Some(sig),
    }
}

/// Whether a signal asked this process to stop.
pub fn interrupted() -> bool {
    received().is_some()
}

/// An error if a signal asked this process to stop.
pub fn check() -> crate::Result<()> {
    match received() {
        Some(sig) => Err(crate::Error::Interrupted(name(sig).to_string())),
        None => Ok(()),
    }
}

/// The exit code of a process ended by `sig`: 128 + the signal number.
pub fn exit_code(sig: i32) -> i32 {
    128 + sig
}

/// The signal's usual name.
pub fn name(sig: i32) -> &'static str {
    use signal_hook::consts::{SIGHUP, SIGINT, SIGTERM};
    match sig {
        SIGINT => "SIGINT",
        SIGTERM => "SIGTERM",
        SIGHUP => "SIGHUP",
        _ => "a signal",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exit_codes_follow_the_shell_convention() {
        use signal_hook::consts::{SIGHUP, SIGINT, SIGTERM};
        assert_eq!(exit_code(SIGINT), 130);
        assert_eq!(exit_code(SIGTERM), 143);
        assert_eq!(exit_code(SIGHUP), 129);
        assert_eq!(name(SIGTERM), "SIGTERM");
    }
}
