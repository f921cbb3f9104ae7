//! The resource guard: a process-wide memory limit, checked before every allocation of the core
//! that grows with `Q^2`, `S Q nz` or the horizon, and fallible allocation of the big buffers, so
//! that a too-large request is refused with [`KoopError::ResourceLimit`] (naming the size, the
//! parameter that causes it and the limit) instead of aborting the process.
//!
//! The limit is [`DEFAULT_MEMORY_LIMIT`] unless the environment variable [`MEMORY_LIMIT_ENV`]
//! (read once, at the first check) or [`set_memory_limit`] says otherwise. Estimates count the
//! buffers the core itself allocates for one operation (with the dense-algebra workspace of faer
//! approximated by whole `Q x Q` matrices); they are upper bounds of the order of the real peak,
//! not exact figures.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::OnceLock;

use faer::Mat;

use crate::error::{KoopError, Result};

/// The default limit: 4 GiB, well below the memory of a typical workstation, far above what the
/// paper's settings need (a fit at `Q = 56` needs under 1 MiB).
pub const DEFAULT_MEMORY_LIMIT: usize = 4 << 30;

/// Environment variable read once for the limit: bytes, or a number with a binary suffix
/// (`K`, `M`, `G`, `T`, optionally followed by `iB` or `B`; all powers of 1024, e.g. `8G`,
/// `1.5GiB`, `512M`), or `unlimited`.
pub const MEMORY_LIMIT_ENV: &str = "KOOPFAST_MEMORY_LIMIT";

/// Set by [`set_memory_limit`]; 0 = not set (then the environment or the default applies).
static OVERRIDE: AtomicUsize = AtomicUsize::new(0);
static FROM_ENV: OnceLock<std::result::Result<Option<usize>, String>> = OnceLock::new();

/// Sets the process-wide memory limit in bytes (`usize::MAX`: no limit). Takes precedence over
/// [`MEMORY_LIMIT_ENV`]. Fails for 0.
pub fn set_memory_limit(bytes: usize) -> Result<()> {
    if bytes == 0 {
        return Err(KoopError::InvalidArgument(
            "the memory limit must be a positive number of bytes, got 0".into(),
        ));
    }
    OVERRIDE.store(bytes, Ordering::Relaxed);
    Ok(())
}

/// The limit in force: [`set_memory_limit`]'s, else [`MEMORY_LIMIT_ENV`]'s, else
/// [`DEFAULT_MEMORY_LIMIT`]. Fails (naming the variable) if the environment variable is set but
/// not a size, so that a typo does not silently fall back to the default.
pub fn memory_limit() -> Result<usize> {
    let o = OVERRIDE.load(Ordering::Relaxed);
    if o != 0 {
        return Ok(o);
    }
    let env = FROM_ENV.get_or_init(|| match std::env::var(MEMORY_LIMIT_ENV) {
        Ok(s) => parse_memory_size(&s).map(Some).map_err(|e| match e {
            KoopError::InvalidArgument(m) => {
                format!("the {MEMORY_LIMIT_ENV} environment variable: {m}")
            }
            other => other.to_string(),
        }),
        Err(std::env::VarError::NotPresent) => Ok(None),
        Err(std::env::VarError::NotUnicode(_)) => Err(format!(
            "{MEMORY_LIMIT_ENV} is not valid unicode; expected a size such as 8G"
        )),
    });
    match env {
        Ok(v) => Ok(v.unwrap_or(DEFAULT_MEMORY_LIMIT)),
        Err(m) => Err(KoopError::InvalidArgument(m.clone())),
    }
}

/// Parses a size: bytes (`4294967296`), a number with a binary suffix (`4G`, `1.5GiB`, `512MB`,
/// `64k`; K, M, G, T are powers of 1024) or `unlimited` (`usize::MAX`).
pub fn parse_memory_size(s: &str) -> Result<usize> {
    let t = s.trim().to_ascii_lowercase();
    if t == "unlimited" || t == "none" {
        return Ok(usize::MAX);
    }
    let bad = || {
        KoopError::InvalidArgument(format!(
            "memory limit {s:?} is not a size: expected bytes or a positive number with K, M, G or T (powers of 1024), e.g. 8G, or 'unlimited'"
        ))
    };
    let body = t
        .strip_suffix("ib")
        .or_else(|| t.strip_suffix('b'))
        .unwrap_or(&t);
    let (num, scale) = match body.chars().last() {
        Some('k') => (&body[..body.len() - 1], 1u64 << 10),
        Some('m') => (&body[..body.len() - 1], 1 << 20),
        Some('g') => (&body[..body.len() - 1], 1 << 30),
        Some('t') => (&body[..body.len() - 1], 1 << 40),
        _ => (body, 1),
    };
    let v: f64 = num.trim().parse().map_err(|_| bad())?;
    let bytes = v * scale as f64;
    if !(bytes.is_finite() && bytes >= 1.0) {
        return Err(bad());
    }
    Ok(if bytes >= usize::MAX as f64 {
        usize::MAX
    } else {
        bytes as usize
    })
}

/// `n` with the product of `dims` elements (saturating: an overflow is `usize::MAX`).
pub fn elements(dims: &[usize]) -> usize {
    dims.iter().fold(1usize, |a, &d| a.saturating_mul(d))
}

/// Bytes of `prod(dims)` `f64` values (saturating).
pub fn f64_bytes(dims: &[usize]) -> usize {
    elements(dims).saturating_mul(8)
}

/// Bytes of `prod(dims)` complex (`c64`) values (saturating).
pub fn c64_bytes(dims: &[usize]) -> usize {
    elements(dims).saturating_mul(16)
}

/// Saturating sum of byte counts.
pub fn total(parts: &[usize]) -> usize {
    parts.iter().fold(0usize, |a, &b| a.saturating_add(b))
}

/// A byte count for messages: `2.44 GiB`, `12.0 MiB`, ... (`usize::MAX` is an overflow).
pub fn format_bytes(b: usize) -> String {
    if b == usize::MAX {
        return "more than 16 EiB (the size overflows)".into();
    }
    let f = b as f64;
    const K: f64 = 1024.0;
    if f >= K * K * K * K {
        format!("{:.2} TiB", f / (K * K * K * K))
    } else if f >= K * K * K {
        format!("{:.2} GiB", f / (K * K * K))
    } else if f >= K * K {
        format!("{:.1} MiB", f / (K * K))
    } else if f >= K {
        format!("{:.1} KiB", f / K)
    } else {
        format!("{b} B")
    }
}

/// Refuses with `ResourceLimit` if `bytes` exceeds the memory limit. `what` names the buffers
/// ("the fit"), `cause` the parameters that size them ("Q = 41664"), `detail` how (may be empty):
/// "the fit would need 155.20 GiB at Q = 41664 (1 task accumulator ...), above the memory limit
/// of 4.00 GiB ...".
pub fn check(what: &str, bytes: usize, cause: &str, detail: &str) -> Result<()> {
    let limit = memory_limit()?;
    if bytes > limit {
        let detail = if detail.is_empty() {
            String::new()
        } else {
            format!(" ({detail})")
        };
        let names: Vec<&str> = cause
            .split(',')
            .map(|p| p.split('=').next().unwrap_or(p).trim())
            .collect();
        return Err(KoopError::ResourceLimit(format!(
            "{what} would need {} at {cause}{detail}, above the memory limit of {}: lower {}, or raise the limit (set_memory_limit, or the {MEMORY_LIMIT_ENV} environment variable)",
            format_bytes(bytes),
            format_bytes(limit),
            names.join(" or "),
        )));
    }
    Ok(())
}

/// The `ResourceLimit` error of a failed allocation of `bytes` for `what`.
pub(crate) fn alloc_failed(what: &str, bytes: usize) -> KoopError {
    KoopError::ResourceLimit(format!(
        "allocating {what} ({}) failed: the system is out of memory or an address-space limit (ulimit -v) was reached",
        format_bytes(bytes)
    ))
}

/// A `Vec` of `len` copies of `value`, allocated fallibly (an allocation failure is a
/// `ResourceLimit` error naming `what`, never an abort).
pub fn try_vec<T: Clone>(len: usize, value: T, what: &str) -> Result<Vec<T>> {
    let mut v = Vec::new();
    v.try_reserve_exact(len)
        .map_err(|_| alloc_failed(what, len.saturating_mul(std::mem::size_of::<T>())))?;
    v.resize(len, value);
    Ok(v)
}

/// An `nrows x ncols` matrix filled with `value`, allocated fallibly (see [`try_vec`]).
pub fn try_mat<T: Clone>(nrows: usize, ncols: usize, value: T, what: &str) -> Result<Mat<T>> {
    let mut m = Mat::<T>::new();
    m.try_reserve(nrows, ncols).map_err(|_| {
        alloc_failed(
            what,
            elements(&[nrows, ncols]).saturating_mul(std::mem::size_of::<T>()),
        )
    })?;
    // Within the reserved capacity: no further allocation.
    m.resize_with(nrows, ncols, |_, _| value.clone());
    Ok(m)
}

/// A zero `f64` matrix, allocated fallibly.
pub fn try_zeros(nrows: usize, ncols: usize, what: &str) -> Result<Mat<f64>> {
    try_mat(nrows, ncols, 0.0, what)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_sizes() {
        assert_eq!(parse_memory_size("4096").unwrap(), 4096);
        assert_eq!(parse_memory_size("4G").unwrap(), 4 << 30);
        assert_eq!(parse_memory_size(" 1.5GiB ").unwrap(), 3 << 29);
        assert_eq!(parse_memory_size("512MB").unwrap(), 512 << 20);
        assert_eq!(parse_memory_size("64k").unwrap(), 64 << 10);
        assert_eq!(parse_memory_size("2T").unwrap(), 2 << 40);
        assert_eq!(parse_memory_size("unlimited").unwrap(), usize::MAX);
        for bad in ["", "G", "-1G", "0", "abc", "1e400", "nan", "4X"] {
            assert!(
                matches!(parse_memory_size(bad), Err(KoopError::InvalidArgument(_))),
                "{bad:?}"
            );
        }
    }

    #[test]
    fn sizes_saturate() {
        assert_eq!(f64_bytes(&[3, 4]), 96);
        assert_eq!(c64_bytes(&[3, 4]), 192);
        assert_eq!(f64_bytes(&[usize::MAX, 2]), usize::MAX);
        assert_eq!(total(&[usize::MAX, 1]), usize::MAX);
        assert_eq!(format_bytes(3 << 29), "1.50 GiB");
        assert!(format_bytes(usize::MAX).contains("overflow"));
    }

    #[test]
    fn fallible_allocations_fail_cleanly() {
        // More than the address space: the allocator refuses at once (capacity overflow).
        let e = try_vec(usize::MAX / 4, 0.0f64, "a test buffer").unwrap_err();
        assert!(matches!(e, KoopError::ResourceLimit(ref m) if m.contains("a test buffer")));
        let e = try_zeros(usize::MAX / 64, 64, "a test matrix").unwrap_err();
        assert!(matches!(e, KoopError::ResourceLimit(_)));
        let m = try_zeros(3, 2, "small").unwrap();
        assert_eq!((m.nrows(), m.ncols(), m[(2, 1)]), (3, 2, 0.0));
        assert_eq!(try_vec(5, 1u8, "small").unwrap(), vec![1u8; 5]);
    }
}
