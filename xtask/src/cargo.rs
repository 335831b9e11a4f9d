//! Running cargo (the one that runs xtask, from `$CARGO`) in the workspace root.

use std::path::Path;
use std::process::{Child, Command, Stdio};

use anyhow::{Context, Result, bail};

fn command(root: &Path, args: &[&str]) -> Command {
    let mut cmd = Command::new(std::env::var("CARGO").unwrap_or_else(|_| "cargo".to_owned()));
    cmd.args(args).current_dir(root);
    cmd
}

/// Runs `cargo ARGS` with the terminal's output; fails when it fails.
pub fn cargo(root: &Path, args: &[&str]) -> Result<()> {
    cargo_with_env(root, args, &[])
}

/// [`cargo`] with environment variables `env` set for it and what it runs.
pub fn cargo_with_env(root: &Path, args: &[&str], env: &[(&str, &str)]) -> Result<()> {
    let status = spawn_cargo_with_env(root, args, env)?
        .wait()
        .with_context(|| format!("running cargo {}", args.join(" ")))?;
    if !status.success() {
        bail!("cargo {} failed ({status})", args.join(" "));
    }
    Ok(())
}

/// Starts `cargo ARGS` with environment variables `env`, the terminal's output, and returns it
/// running.
pub fn spawn_cargo_with_env(root: &Path, args: &[&str], env: &[(&str, &str)]) -> Result<Child> {
    command(root, args)
        .envs(env.iter().copied())
        .spawn()
        .with_context(|| format!("starting cargo {}", args.join(" ")))
}

/// Runs `cargo ARGS` and returns its standard output (standard error goes to the terminal).
pub fn cargo_stdout(root: &Path, args: &[&str]) -> Result<String> {
    let out = command(root, args)
        .stderr(Stdio::inherit())
        .output()
        .with_context(|| format!("running cargo {}", args.join(" ")))?;
    if !out.status.success() {
        bail!("cargo {} failed ({})", args.join(" "), out.status);
    }
    String::from_utf8(out.stdout).with_context(|| format!("cargo {}: output", args.join(" ")))
}
