//! The `vcdn` binary: parse arguments, run, turn any error into one line and an exit code.

use clap::Parser as _;

fn main() {
    tune_allocator();
    let cli = match vcdn::cli::Cli::try_parse() {
        Ok(cli) => cli,
        // Help and version go to stdout as clap prints them; a usage error is one line.
        Err(e) if !e.use_stderr() => e.exit(),
        Err(e) => {
            // clap's first paragraph says what is wrong (the rest is usage and tips).
            let text = e.render().to_string();
            let first: Vec<&str> = text
                .trim_start()
                .lines()
                .take_while(|l| !l.trim().is_empty())
                .map(str::trim)
                .collect();
            let line = first.join(" ");
            eprintln!("error: {}", line.trim_start_matches("error: "));
            std::process::exit(2);
        }
    };
    let result = vcdn::cli::run(cli);
    // A signal ends the process with 128 + its number once the work has stopped cleanly
    // (staging removed, a training run's final checkpoint written), whatever it returned.
    if let Some(sig) = vcdn::interrupt::received() {
        if let Err(err) = &result {
            eprintln!("error: {}", one_line(err));
        }
        std::process::exit(vcdn::interrupt::exit_code(sig));
    }
    if let Err(err) = result {
        eprintln!("error: {}", one_line(&err));
        std::process::exit(exit_code(&err));
    }
}

/// 2 for usage errors (as clap's own), 1 for everything else.
fn exit_code(err: &anyhow::Error) -> i32 {
    err.chain()
        .find_map(|e| e.downcast_ref::<vcdn::Error>())
        .map_or(1, vcdn::Error::exit_code)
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
