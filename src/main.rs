//! The `vcdn` binary: parse arguments, run, turn any error into one line and an exit code.

use clap::Parser;

fn main() {
    tune_allocator();
    let cli = vcdn::cli::Cli::parse();
    if let Err(err) = vcdn::cli::run(cli) {
        eprintln!("error: {}", one_line(&err));
        std::process::exit(1);
    }
}

/// The whole context chain on one line; candle errors without their backtraces.
fn one_line(err: &anyhow::Error) -> String {
    let parts: Vec<String> = err
        .chain()
        .map(|e| match e.downcast_ref::<candle_core::Error>() {
            Some(c) => vcdn::error::candle_message(c),
            None => e.to_string(),
        })
        .collect();
    // A context repeats its source's text when it was built with `{e}`; keep the chain short.
    let mut out: Vec<String> = Vec::new();
    for p in parts {
        if !out.last().is_some_and(|prev| prev.contains(&p)) {
            out.push(p);
        }
    }
    out.join(": ").replace('\n', "; ")
}

/// Training and inference allocate and free tensors of many megabytes every step; glibc's
/// defaults hand each back to the kernel (mmap/munmap and page faults every time). Keeping
/// them in the heap cut a training step by about a quarter here.
fn tune_allocator() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes allocator parameters; called before any other thread exists.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
    }
}
