//! The flags several commands share, read one way.

use std::path::Path;

use anyhow::{Context, Result};
use tvcache_methods::Method;
use tvcache_model::{Backend, Vla};
use tvcache_types::Retention;

/// `--method` and `--retention`, each checked, with the flag named in the error.
pub fn method_and_retention(method: &str, retention: f64) -> Result<(Method, Retention)> {
    let method: Method = method
        .parse()
        .map_err(|e| anyhow::anyhow!("--method: {e}"))?;
    let retention = Retention::new(retention).map_err(|e| anyhow::anyhow!("--retention: {e}"))?;
    Ok((method, retention))
}

/// The policy in `--model DIR`, on the default backend's device.
pub fn load_model(dir: &Path) -> Result<Vla> {
    let device = Backend::default().device();
    Vla::load(dir, &device).with_context(|| {
        format!(
            "loading the model from {} (pass --model DIR)",
            dir.display()
        )
    })
}
