//! What a set of sums over snapshot pairs is a sum *of*: the dictionary (by a fingerprint of its
//! hyperparameters) and the data layout (`nx`, `nu`). Accumulators carry it, so that sums of
//! different dictionaries or layouts, which have the same `Q` by accident, never merge into a
//! meaningless model.

use crate::dictionary::AnyDictionary;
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
    fn text(&mut self, t: &str) {
        self.usize(t.len());
        self.bytes(t.as_bytes());
    }
    fn indices(&mut self, v: &[usize]) {
        self.usize(v.len());
        for &i in v {
            self.usize(i);
        }
    }
}

/// The one description of a built-in dictionary or noise model: a kind and named parameters.
/// The core builds the object from it (validating every parameter, naming it), pickles through it
/// and fingerprints it, so a new dictionary or noise model is described once, where it is built.
#[derive(Clone, Debug, PartialEq)]
pub struct Spec {
    pub kind: String,
    pub params: Vec<(String, SpecValue)>,
}

/// A parameter value of a [`Spec`].
#[derive(Clone, Debug, PartialEq)]
pub enum SpecValue {
    Int(usize),
    Ints(Vec<usize>),
    Real(f64),
    /// A real array of `shape` (row-major `data`); `shape = []` is a scalar.
    Array {
        shape: Vec<usize>,
        data: Vec<f64>,
    },
    Text(String),
    List(Vec<Spec>),
}

impl Spec {
    pub fn new(kind: &str, params: Vec<(&str, SpecValue)>) -> Spec {
        Spec {
            kind: kind.to_string(),
            params: params
                .into_iter()
                .map(|(n, v)| (n.to_string(), v))
                .collect(),
        }
    }

    /// A 1-D array parameter value.
    pub fn vector(v: &[f64]) -> SpecValue {
        SpecValue::Array {
            shape: vec![v.len()],
            data: v.to_vec(),
        }
    }

    /// Fails naming the first parameter not in `known` (and the ones expected).
    pub fn check_names(&self, what: &str, known: &[&str]) -> Result<()> {
        for (n, _) in &self.params {
            if !known.contains(&n.as_str()) {
                return Err(KoopError::InvalidArgument(format!(
                    "{what} has no parameter {n:?} (its parameters: {})",
                    known.join(", ")
                )));
            }
        }
        Ok(())
    }

    fn value(&self, name: &str) -> Result<&SpecValue> {
        self.params
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, v)| v)
            .ok_or_else(|| {
                KoopError::InvalidArgument(format!("{} needs the parameter {name}", self.kind))
            })
    }

    fn wrong(&self, name: &str, want: &str) -> KoopError {
        KoopError::InvalidArgument(format!("{name} of {} must be {want}", self.kind))
    }

    pub fn int(&self, name: &str) -> Result<usize> {
        match self.value(name)? {
            SpecValue::Int(v) => Ok(*v),
            _ => Err(self.wrong(name, "an integer")),
        }
    }

    /// A list of integers (an empty list of either type counts).
    pub fn ints(&self, name: &str) -> Result<Vec<usize>> {
        match self.value(name)? {
            SpecValue::Ints(v) => Ok(v.clone()),
            SpecValue::List(v) if v.is_empty() => Ok(Vec::new()),
            _ => Err(self.wrong(name, "a list of integers")),
        }
    }

    pub fn real(&self, name: &str) -> Result<f64> {
        match self.value(name)? {
            SpecValue::Real(v) => Ok(*v),
            SpecValue::Int(v) => Ok(*v as f64),
            SpecValue::Array { shape, data } if shape.is_empty() => Ok(data[0]),
            _ => Err(self.wrong(name, "a real number")),
        }
    }

    /// A real array (shape, row-major data); a number is an array of shape `[]`.
    pub fn array(&self, name: &str) -> Result<(Vec<usize>, Vec<f64>)> {
        match self.value(name)? {
            SpecValue::Array { shape, data } => Ok((shape.clone(), data.clone())),
            SpecValue::Real(v) => Ok((vec![], vec![*v])),
            SpecValue::Int(v) => Ok((vec![], vec![*v as f64])),
            _ => Err(self.wrong(name, "a real array")),
        }
    }

    pub fn text(&self, name: &str) -> Result<&str> {
        match self.value(name)? {
            SpecValue::Text(v) => Ok(v),
            _ => Err(self.wrong(name, "a string")),
        }
    }

    /// A list of specs (an empty list of either type counts).
    pub fn list(&self, name: &str) -> Result<Vec<Spec>> {
        match self.value(name)? {
            SpecValue::List(v) => Ok(v.clone()),
            SpecValue::Ints(v) if v.is_empty() => Ok(Vec::new()),
            _ => Err(self.wrong(name, "a list of specs")),
        }
    }

    /// A fingerprint of the kind and every parameter (equal specs, equal fingerprints; a
    /// collision between different ones has probability about 2^-64).
    pub fn fingerprint(&self) -> u64 {
        let mut h = Fnv::new();
        self.encode(&mut h);
        h.0
    }

    fn encode(&self, h: &mut Fnv) {
        h.text(&self.kind);
        h.usize(self.params.len());
        for (n, v) in &self.params {
            h.text(n);
            match v {
                SpecValue::Int(i) => {
                    h.u64(1);
                    h.usize(*i);
                }
                SpecValue::Ints(v) => {
                    h.u64(2);
                    h.indices(v);
                }
                SpecValue::Real(x) => {
                    h.u64(3);
                    h.f64(*x);
                }
                SpecValue::Array { shape, data } => {
                    h.u64(4);
                    h.indices(shape);
                    for &x in data {
                        h.f64(x);
                    }
                }
                SpecValue::Text(t) => {
                    h.u64(5);
                    h.text(t);
                }
                SpecValue::List(l) => {
                    h.u64(6);
                    h.usize(l.len());
                    for s in l {
                        s.encode(h);
                    }
                }
            }
        }
    }
}

/// A fingerprint of a dictionary's family and hyperparameters: of its [`Spec`].
pub fn dictionary_fingerprint(d: &AnyDictionary) -> u64 {
    d.spec().fingerprint()
}

/// A fingerprint of a noise model's kind and parameters: of its [`Spec`].
pub fn noise_fingerprint(noise: &crate::noise::NoiseModel) -> u64 {
    noise.spec().fingerprint()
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
