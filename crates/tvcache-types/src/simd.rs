//! Which vector unit the kernels run on: the widest the CPU has, chosen at run time, unless the
//! `TVCACHE_MAX_ISA` environment variable caps it.
//!
//! One build runs on every x86-64 CPU and gives the same bits on each (`entropy::vectorized`,
//! and the model's kernels). The cap makes a narrower CPU's path measurable and checkable on a
//! wider one: `TVCACHE_MAX_ISA=avx2` runs the AVX2 + FMA code on an AVX-512 machine, and
//! `baseline` the SSE2 one. It changes which instructions run, never a result.

use std::sync::OnceLock;

/// The environment variable that caps the vector unit.
pub const MAX_ISA_VAR: &str = "TVCACHE_MAX_ISA";

/// A vector unit the kernels are compiled for, narrowest first.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Isa {
    /// The architecture's baseline (SSE2 on x86-64), and every non-x86 target.
    Baseline,
    /// AVX2 with FMA (x86-64-v3).
    Avx2,
    /// AVX-512 F/BW/CD/DQ/VL (x86-64-v4).
    Avx512,
}

impl Isa {
    /// Every value, narrowest first.
    pub const ALL: [Isa; 3] = [Isa::Baseline, Isa::Avx2, Isa::Avx512];

    /// The name `TVCACHE_MAX_ISA` takes.
    pub fn name(self) -> &'static str {
        match self {
            Isa::Baseline => "baseline",
            Isa::Avx2 => "avx2",
            Isa::Avx512 => "avx512",
        }
    }

    /// The widest unit this CPU has, whatever the cap.
    pub fn detected() -> Isa {
        #[cfg(target_arch = "x86_64")]
        {
            if pulp::x86::V4::try_new().is_some() {
                return Isa::Avx512;
            }
            if pulp::x86::V3::try_new().is_some() {
                return Isa::Avx2;
            }
        }
        Isa::Baseline
    }
}

/// The cap `value` of `TVCACHE_MAX_ISA` names, or a one-line error naming the variable and the
/// value.
pub fn parse_cap(value: &str) -> Result<Isa, String> {
    Isa::ALL
        .into_iter()
        .find(|isa| isa.name() == value)
        .ok_or_else(|| {
            let names: Vec<&str> = Isa::ALL.iter().map(|isa| isa.name()).collect();
            format!(
                "{MAX_ISA_VAR}: `{value}` is not one of {}",
                names.join(", ")
            )
        })
}

/// The cap the environment sets: `None` where `TVCACHE_MAX_ISA` is unset or empty. Programs
/// call this first, so a bad value is a clean error rather than [`ceiling`]'s panic.
pub fn cap_from_env() -> Result<Option<Isa>, String> {
    match std::env::var(MAX_ISA_VAR) {
        Ok(value) if value.is_empty() => Ok(None),
        Ok(value) => parse_cap(&value).map(Some),
        Err(std::env::VarError::NotPresent) => Ok(None),
        Err(std::env::VarError::NotUnicode(_)) => {
            Err(format!("{MAX_ISA_VAR}: the value is not UTF-8"))
        }
    }
}

/// The widest unit the kernels may use in this process: the cap, read once, or no cap.
///
/// # Panics
///
/// If `TVCACHE_MAX_ISA` holds something else than a unit's name; [`cap_from_env`] reports that
/// as an error.
pub fn ceiling() -> Isa {
    static CEILING: OnceLock<Isa> = OnceLock::new();
    *CEILING.get_or_init(|| match cap_from_env() {
        Ok(cap) => cap.unwrap_or(Isa::Avx512),
        Err(e) => panic!("{e}"),
    })
}

/// The unit the kernels run on: the CPU's widest, capped by [`ceiling`].
pub fn active() -> Isa {
    Isa::detected().min(ceiling())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_parse_back_and_others_are_named_in_the_error() {
        for isa in Isa::ALL {
            assert_eq!(parse_cap(isa.name()), Ok(isa));
        }
        let e = parse_cap("AVX2").unwrap_err();
        assert_eq!(
            e,
            "TVCACHE_MAX_ISA: `AVX2` is not one of baseline, avx2, avx512"
        );
        assert!(parse_cap("sse4").is_err());
    }

    #[test]
    fn the_active_unit_is_never_wider_than_the_cpu_or_the_cap() {
        assert!(active() <= Isa::detected());
        assert!(active() <= ceiling());
    }
}
