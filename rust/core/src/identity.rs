//! What a set of sums over snapshot pairs is a sum *of*: the dictionary (by a fingerprint of its
//! hyperparameters) and the data layout (`nx`, `nu`). Accumulators carry it, so that sums of
//! different dictionaries or layouts, which have the same `Q` by accident, never merge into a
//! meaningless model.

use crate::dictionary::{AnyDictionary, Dictionary, RbfKind};
use crate::error::{KoopError, Result};

/// FNV-1a (64 bit) over a canonical little-endian encoding: stable across platforms, processes
/// and versions of Rust, so it can be stored with an accumulator's state.
struct Fnv(u64);

impl Fnv {
    fn new() -> Self {
        Fnv(0xcbf2_9ce4_8422_2325)
    }
    fn bytes(&mut self, b: &[u8]) {
        for &x in b {
            self.0 ^= x as u64;
            self.0 = self.0.wrapping_mul(0x0000_0100_0000_01b3);
        }
    }
    fn u64(&mut self, v: u64) {
        self.bytes(&v.to_le_bytes());
    }
    fn usize(&mut self, v: usize) {
        self.u64(v as u64);
    }
    fn f64(&mut self, v: f64) {
        // -0.0 and 0.0 define the same features.
        let v = if v == 0.0 { 0.0 } else { v };
        self.u64(v.to_bits());
    }
    fn indices(&mut self, v: &[usize]) {
        self.usize(v.len());
        for &i in v {
            self.usize(i);
        }
    }
}

fn encode(d: &AnyDictionary, h: &mut Fnv) {
    h.usize(d.dim_z());
    match d {
        AnyDictionary::Polynomial(p) => {
            h.u64(1);
            h.usize(p.degree());
        }
        AnyDictionary::Trigonometric(t) => {
            h.u64(2);
            h.indices(t.angles());
            h.indices(t.multipliers());
        }
        AnyDictionary::RadialBasis(r) => {
            h.u64(3);
            match r.kind() {
                RbfKind::ThinPlate => h.u64(0),
                RbfKind::Gaussian => {
                    h.u64(1);
                    h.f64(r.epsilon());
                }
            }
            h.usize(r.n_centers());
            for &c in r.centers() {
                h.f64(c);
            }
        }
        AnyDictionary::Concat(c) => {
            h.u64(4);
            h.usize(c.parts().len());
            for p in c.parts() {
                encode(p, h);
            }
        }
    }
}

/// A fingerprint of a dictionary's family and hyperparameters (equal dictionaries, equal
/// fingerprints; a collision between different ones has probability about 2^-64).
pub fn dictionary_fingerprint(d: &AnyDictionary) -> u64 {
    let mut h = Fnv::new();
    encode(d, &mut h);
    h.0
}

/// A fingerprint of a noise model's kind and parameters (the same in every process).
pub fn noise_fingerprint(noise: &crate::noise::NoiseModel) -> u64 {
    use crate::noise::NoiseModel;
    let mut h = Fnv::new();
    let mut values = |kind: u64, vs: &[&[f64]]| {
        h.u64(kind);
        for v in vs {
            h.usize(v.len());
            for &x in *v {
                h.f64(x);
            }
        }
    };
    match noise {
        NoiseModel::Uniform { low, high } => values(1, &[low, high]),
        NoiseModel::Gaussian { mean, std } => values(2, &[mean, std]),
        NoiseModel::Samples { rows, nx } => {
            values(3, &[rows]);
            h.usize(*nx);
        }
    }
    h.0
}

/// One fingerprint of several (order matters).
pub fn combine(parts: &[u64]) -> u64 {
    let mut h = Fnv::new();
    for &p in parts {
        h.u64(p);
    }
    h.0
}

/// The identity of a set of sums: dictionary fingerprint (`None` for features evaluated outside
/// the core, e.g. a user's Python callable, which cannot be fingerprinted), `Q`, `nx`, `nu`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct AccumulatorIdentity {
    pub dictionary: Option<u64>,
    pub n_features: usize,
    pub nx: usize,
    pub nu: usize,
}

impl AccumulatorIdentity {
    /// Fails with `InvalidArgument` listing every difference, unless `self == other`.
    /// `context` says what was attempted ("merge", "accumulate").
    pub fn ensure_same(&self, other: &AccumulatorIdentity, context: &str) -> Result<()> {
        if self == other {
            return Ok(());
        }
        let fp =
            |d: Option<u64>| d.map_or("a user dictionary".to_string(), |v| format!("{v:#018x}"));
        let mut diff = Vec::new();
        if self.dictionary != other.dictionary {
            diff.push(format!(
                "the dictionary differs (fingerprint {} vs {})",
                fp(self.dictionary),
                fp(other.dictionary)
            ));
        }
        if self.n_features != other.n_features {
            diff.push(format!("Q = {} vs {}", self.n_features, other.n_features));
        }
        if self.nx != other.nx {
            diff.push(format!("nx = {} vs {}", self.nx, other.nx));
        }
        if self.nu != other.nu {
            diff.push(format!("nu = {} vs {}", self.nu, other.nu));
        }
        Err(KoopError::InvalidArgument(format!(
            "cannot {context}: the sums were built with another dictionary or data layout: {}",
            diff.join(", ")
        )))
    }
}
