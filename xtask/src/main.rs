//! `cargo xtask ci` | `cargo xtask reproduce [--check]` | `cargo xtask bench-peer` |
//! `cargo xtask closed-loop` | `cargo xtask cross-width`.

use std::path::Path;
use std::process::ExitCode;

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    // The workspace root: xtask lives one level below it. Cargo sets CARGO_MANIFEST_DIR when it
    // runs the binary too; that value wins over the compile-time one, which names the checkout
    // the binary was built in (another clone sharing the target directory, possibly gone).
    let manifest_dir = std::env::var_os("CARGO_MANIFEST_DIR").map_or_else(
        || env!("CARGO_MANIFEST_DIR").into(),
        std::path::PathBuf::from,
    );
    let root = manifest_dir.parent().unwrap_or(Path::new("."));
    let result = match args.as_slice() {
        ["ci"] => xtask::ci(root),
        ["reproduce"] => xtask::reproduce(root, false),
        ["reproduce", "--check"] => xtask::reproduce(root, true),
        ["bench-peer"] => xtask::bench_peer(root),
        ["closed-loop", rest @ ..] => {
            xtask::ClosedLoopArgs::parse(root, rest).and_then(|a| xtask::closed_loop(root, &a))
        }
        ["cross-width", rest @ ..] => {
            xtask::CrossWidthArgs::parse(root, rest).and_then(|a| xtask::cross_width(root, &a))
        }
        _ => {
            eprintln!(
                "usage: cargo xtask ci | cargo xtask reproduce [--check] | cargo xtask bench-peer | cargo xtask closed-loop [--episodes-per-task N] [--vanilla-episodes-per-task M] [--seed-start S] [--query-every Q] [--max-env-steps H] [--shard I/N] [--python PATH] [--work DIR] [--model DIR] [--out DIR] [--methods a,b] [--retentions r,…] [--report-only] | cargo xtask cross-width [--cpus Haswell,qemu64] [--episode DIR] [--retentions R]"
            );
            return ExitCode::from(2);
        }
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(1)
        }
    }
}
