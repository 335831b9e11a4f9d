//! Developer tasks behind `cargo xtask`, as a library so tests can run their logic.
//!
//! - `ci`: what `.ci/run` runs (format check, clippy, the README's test command, the drift check
//!   of `docs/results/`).
//! - `reproduce [--check]`: runs `tvcache sweep` on the bundled fixtures with the bundled model
//!   into a scratch directory, adds the OpenVLA-OFT FLOPs table (`tvcache flops`), and replaces
//!   `docs/results/` with the result — or, with `--check`, compares the deterministic files
//!   byte for byte with `docs/results/` and fails on the first difference ([`check_generated`]).
//!   Timing files (names ending in `_timing`) are regenerated but never checked; the check's
//!   sweep runs as one-thread shards side by side and `tvcache merge` joins them.
//! - `bench-peer`: the burn forward and training step against PyTorch on the same work,
//!   alternating, into `docs/results/peer_timing.md` (needs a PyTorch environment; never part of
//!   the tests).
//!
//! - `closed-loop`: every cell of the grid in closed loop on Meta-World through `tvcache serve`
//!   and `tools/eval_metaworld.py`, beside the open-loop proxy of the same cells, into
//!   `docs/results/closed_loop.md` (needs the driver's Python environment; never part of the
//!   tests).
//!
//! - `cross-width`: the `tvcache` binary's deterministic outputs on one episode natively and
//!   under QEMU's user-mode emulator with CPU models without AVX-512 (`Haswell`) and without
//!   AVX2 (`qemu64`), compared exactly (needs `qemu-x86_64`; never part of the tests).
//!
//! xtask runs the `tvcache` binary through `cargo run` and depends on no workspace crate, so
//! building it never builds burn.

#![deny(missing_docs)]

mod cargo;
mod closed_loop;
mod cross_width;
mod drift;
mod flops_table;
mod peer;
mod reproduce;

pub use cargo::{cargo, cargo_stdout};
pub use closed_loop::{ClosedLoopArgs, Z95, closed_loop, kendall_tau_b, wilson_interval};
pub use cross_width::{CrossWidthArgs, cross_width, first_difference, without_timing};
pub use drift::{check_generated, is_timing};
pub use flops_table::{MARKER, flops_tables, scaled_counts, schedule_spec};
pub use peer::bench_peer;
pub use reproduce::{ci, reproduce};
