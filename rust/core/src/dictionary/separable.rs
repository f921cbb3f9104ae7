//! Built-in features as products of one-coordinate functions ("atoms"), and the algebra of their
//! products: what the deconvolved estimators need (method.md, last section), because an unbiased
//! estimator of a product over independent coordinates is the product of per-coordinate ones.
//!
//! An atom is `t^power * wave(t) * bump(t)` with `wave` one of `1, cos(k t), sin(k t)` (integer
//! `k >= 1`) and `bump` either 1 or `exp(-a (t - center)^2)`. Products of atoms of one coordinate
//! are again sums of atoms: powers add, `cos a cos b = (cos(a - b) + cos(a + b)) / 2` and its
//! siblings, and two bumps combine into one by completing the square.

use std::collections::HashMap;

/// The trigonometric part of an [`Atom`]: `1`, `cos(k t)` or `sin(k t)` with `k >= 1`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Wave {
    One,
    Cos(u32),
    Sin(u32),
}

impl Wave {
    /// The frequency `k` (0 for `One`).
    pub fn frequency(&self) -> u32 {
        match *self {
            Wave::One => 0,
            Wave::Cos(k) | Wave::Sin(k) => k,
        }
    }

    fn cos(k: u32) -> Wave {
        if k == 0 {
            Wave::One
        } else {
            Wave::Cos(k)
        }
    }

    fn value(&self, t: f64) -> f64 {
        match *self {
            Wave::One => 1.0,
            Wave::Cos(k) => (f64::from(k) * t).cos(),
            Wave::Sin(k) => (f64::from(k) * t).sin(),
        }
    }

    /// `self * other` as a sum of waves with coefficients.
    fn times(self, other: Wave) -> Vec<(f64, Wave)> {
        use Wave::*;
        match (self, other) {
            (One, w) | (w, One) => vec![(1.0, w)],
            (Cos(a), Cos(b)) => vec![(0.5, Wave::cos(a + b)), (0.5, Wave::cos(a.abs_diff(b)))],
            (Sin(a), Sin(b)) => vec![(0.5, Wave::cos(a.abs_diff(b))), (-0.5, Wave::cos(a + b))],
            (Sin(a), Cos(b)) | (Cos(b), Sin(a)) => {
                // sin a cos b = (sin(a + b) + sin(a - b)) / 2.
                let mut v = vec![(0.5, Sin(a + b))];
                if a != b {
                    v.push((if a > b { 0.5 } else { -0.5 }, Sin(a.abs_diff(b))));
                }
                v
            }
        }
    }
}

/// A Gaussian factor `exp(-a (t - center)^2)`, `a > 0`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Bump {
    pub a: f64,
    pub center: f64,
}

/// A function of one coordinate: `t^power * wave(t) * bump(t)` (no bump: factor 1).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Atom {
    pub power: u32,
    pub wave: Wave,
    pub bump: Option<Bump>,
}

/// Bit pattern of a float with `-0.0` folded into `0.0`, for hashing.
fn bits(v: f64) -> u64 {
    if v == 0.0 {
        0
    } else {
        v.to_bits()
    }
}

/// A hashable identity of an [`Atom`] (floats by bit pattern).
pub type AtomKey = (u32, Wave, Option<(u64, u64)>);

impl Atom {
    /// `t^power`.
    pub fn power(power: u32) -> Atom {
        Atom {
            power,
            wave: Wave::One,
            bump: None,
        }
    }

    /// Whether the atom is the constant 1.
    pub fn is_one(&self) -> bool {
        self.power == 0 && self.wave == Wave::One && self.bump.is_none()
    }

    pub fn key(&self) -> AtomKey {
        (
            self.power,
            self.wave,
            self.bump.map(|b| (bits(b.a), bits(b.center))),
        )
    }

    /// The atom's value at `t`.
    pub fn value(&self, t: f64) -> f64 {
        let b = self
            .bump
            .map_or(1.0, |b| (-b.a * (t - b.center) * (t - b.center)).exp());
        t.powi(self.power as i32) * self.wave.value(t) * b
    }

    /// `self * other` (same coordinate) as a sum of atoms with coefficients.
    pub fn times(&self, other: &Atom) -> Vec<(f64, Atom)> {
        let power = self.power + other.power;
        let (bump, scale) = match (self.bump, other.bump) {
            (None, b) | (b, None) => (b, 1.0),
            (Some(p), Some(q)) => {
                // -p.a (t - p.c)^2 - q.a (t - q.c)^2 = -a (t - c)^2 - (p.a q.a / a) (p.c - q.c)^2.
                let a = p.a + q.a;
                let center = (p.a * p.center + q.a * q.center) / a;
                let d = p.center - q.center;
                (Some(Bump { a, center }), (-(p.a * q.a / a) * d * d).exp())
            }
        };
        self.wave
            .times(other.wave)
            .into_iter()
            .map(|(c, wave)| (scale * c, Atom { power, wave, bump }))
            .collect()
    }
}

/// A product of atoms of distinct coordinates, times a coefficient:
/// `coef * prod_(c, atom) atom(z_c)`, `factors` sorted by coordinate, no factor the constant 1.
#[derive(Clone, Debug, PartialEq)]
pub struct Term {
    pub coef: f64,
    pub factors: Vec<(usize, Atom)>,
}

/// A hashable identity of a [`Term`]'s factors (the coefficient excluded).
pub type TermKey = Vec<(usize, AtomKey)>;

impl Term {
    /// The constant 1.
    pub fn one() -> Term {
        Term {
            coef: 1.0,
            factors: Vec::new(),
        }
    }

    /// `z_c`.
    pub fn coordinate(c: usize) -> Term {
        Term {
            coef: 1.0,
            factors: vec![(c, Atom::power(1))],
        }
    }

    /// From factors in any order (identity atoms dropped); coordinates must be distinct.
    pub fn from_factors(coef: f64, mut factors: Vec<(usize, Atom)>) -> Term {
        factors.retain(|(_, a)| !a.is_one());
        factors.sort_by_key(|f| f.0);
        Term { coef, factors }
    }

    pub fn key(&self) -> TermKey {
        self.factors.iter().map(|(c, a)| (*c, a.key())).collect()
    }

    /// The term's value at `z`.
    pub fn value(&self, z: &[f64]) -> f64 {
        self.factors
            .iter()
            .fold(self.coef, |acc, (c, a)| acc * a.value(z[*c]))
    }

    /// `self * other` as a sum of terms (equal factors merged, zero coefficients dropped).
    pub fn times(&self, other: &Term) -> Vec<Term> {
        // Per coordinate, the options (coefficient, atom) the product expands into.
        let mut per_coord: Vec<(usize, Vec<(f64, Atom)>)> = Vec::new();
        let (mut i, mut j) = (0, 0);
        let (a, b) = (&self.factors, &other.factors);
        while i < a.len() || j < b.len() {
            if j == b.len() || (i < a.len() && a[i].0 < b[j].0) {
                per_coord.push((a[i].0, vec![(1.0, a[i].1)]));
                i += 1;
            } else if i == a.len() || b[j].0 < a[i].0 {
                per_coord.push((b[j].0, vec![(1.0, b[j].1)]));
                j += 1;
            } else {
                per_coord.push((a[i].0, a[i].1.times(&b[j].1)));
                i += 1;
                j += 1;
            }
        }
        let mut terms = vec![Term {
            coef: self.coef * other.coef,
            factors: Vec::new(),
        }];
        for (c, options) in &per_coord {
            let mut next = Vec::with_capacity(terms.len() * options.len());
            for t in &terms {
                for (k, atom) in options {
                    let mut f = t.factors.clone();
                    if !atom.is_one() {
                        f.push((*c, *atom));
                    }
                    next.push(Term {
                        coef: t.coef * k,
                        factors: f,
                    });
                }
            }
            terms = next;
        }
        merge_terms(terms)
    }
}

/// Sums the coefficients of equal terms (first occurrence order) and drops zero ones.
pub fn merge_terms(terms: Vec<Term>) -> Vec<Term> {
    let mut index: HashMap<TermKey, usize> = HashMap::new();
    let mut out: Vec<Term> = Vec::new();
    for t in terms {
        match index.get(&t.key()) {
            Some(&k) => out[k].coef += t.coef,
            None => {
                index.insert(t.key(), out.len());
                out.push(t);
            }
        }
    }
    out.retain(|t| t.coef != 0.0);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Products of atoms and terms equal the products of their values.
    #[test]
    fn products_match_values() {
        let atoms = [
            Atom::power(0),
            Atom::power(2),
            Atom {
                power: 1,
                wave: Wave::Sin(1),
                bump: None,
            },
            Atom {
                power: 0,
                wave: Wave::Cos(2),
                bump: None,
            },
            Atom {
                power: 3,
                wave: Wave::Sin(3),
                bump: None,
            },
            Atom {
                power: 1,
                wave: Wave::Cos(1),
                bump: Some(Bump {
                    a: 0.7,
                    center: -0.3,
                }),
            },
            Atom {
                power: 0,
                wave: Wave::One,
                bump: Some(Bump {
                    a: 1.9,
                    center: 0.4,
                }),
            },
        ];
        for x in &atoms {
            for y in &atoms {
                for t in [-1.3, -0.2, 0.0, 0.45, 2.1] {
                    let direct = x.value(t) * y.value(t);
                    let sum: f64 = x.times(y).iter().map(|(c, a)| c * a.value(t)).sum();
                    assert!(
                        (direct - sum).abs() <= 1e-14 * (1.0 + direct.abs()),
                        "{x:?} * {y:?} at {t}: {direct} vs {sum}"
                    );
                }
            }
        }
        let s = Term::from_factors(2.0, vec![(2, atoms[2]), (0, atoms[1]), (1, atoms[0])]);
        let u = Term::from_factors(-0.5, vec![(2, atoms[3]), (1, atoms[5]), (3, atoms[6])]);
        assert_eq!(s.factors.len(), 2);
        let z = [0.3, -0.8, 1.1, 0.2];
        let direct = s.value(&z) * u.value(&z);
        let sum: f64 = s.times(&u).iter().map(|t| t.value(&z)).sum();
        assert!((direct - sum).abs() <= 1e-14 * (1.0 + direct.abs()));
        // sin(t) * sin(t) = (1 - cos 2t) / 2: two terms, the constant one without factors.
        let sin = Term::from_factors(
            1.0,
            vec![(
                0,
                Atom {
                    power: 0,
                    wave: Wave::Sin(1),
                    bump: None,
                },
            )],
        );
        let p = sin.times(&sin);
        assert_eq!(p.len(), 2);
        assert!(p.iter().any(|t| t.factors.is_empty() && t.coef == 0.5));
    }
}
