//! Sines and cosines of angle coordinates, alone and times other coordinates.

use super::{check_nz, Atom, Dictionary, Extras, Term, Wave};
use crate::error::{KoopError, Result};

/// Sines and cosines of some coordinates ("angles"), alone and multiplied by other coordinates.
///
/// Feature order: `[1, z_0, ..., z_{nz-1}]`, then for each `a` in `angles`: `sin(z_a), cos(z_a)`;
/// then for each `a` in `angles`, for each `i` in `multipliers`: `sin(z_a) * z_i, cos(z_a) * z_i`.
/// `Q = 1 + nz + 2 * n_angles * (1 + n_multipliers)`. [`Dictionary::selection`] is
/// `[1, 2, ..., nz]`.
///
/// A multiplier may also be an angle (`sin(z_a) * z_a` is differentiated correctly). For a unicycle
/// `z = [x, y, theta, v, omega]`, `angles = [2]`, `multipliers = [3, 4]` gives `v cos(theta)` etc.
#[derive(Debug, Clone)]
pub struct Trigonometric {
    nz: usize,
    angles: Vec<usize>,
    multipliers: Vec<usize>,
}

fn check_indices(what: &str, idx: &[usize], nz: usize) -> Result<()> {
    for (k, &i) in idx.iter().enumerate() {
        if i >= nz {
            return Err(KoopError::InvalidArgument(format!(
                "{what}[{k}] = {i} is out of range for nz = {nz}"
            )));
        }
        if idx[..k].contains(&i) {
            return Err(KoopError::InvalidArgument(format!(
                "{what} contains {i} twice"
            )));
        }
    }
    Ok(())
}

impl Trigonometric {
    /// `angles`: nonempty, distinct indices `< nz`; `multipliers`: distinct indices `< nz`
    /// (may be empty, may overlap `angles`).
    pub fn new(nz: usize, angles: Vec<usize>, multipliers: Vec<usize>) -> Result<Self> {
        check_nz(nz)?;
        if angles.is_empty() {
            return Err(KoopError::InvalidArgument("angles must be nonempty".into()));
        }
        check_indices("angles", &angles, nz)?;
        check_indices("multipliers", &multipliers, nz)?;
        Ok(Trigonometric {
            nz,
            angles,
            multipliers,
        })
    }

    pub fn angles(&self) -> &[usize] {
        &self.angles
    }

    pub fn multipliers(&self) -> &[usize] {
        &self.multipliers
    }
}

impl Extras for Trigonometric {
    /// `sin(a)`, `cos(a)` per angle, then `sin(a) i`, `cos(a) i` per angle and multiplier.
    fn extra_names(&self, names: &[String]) -> Vec<String> {
        let mut out = Vec::with_capacity(self.n_extras());
        for &a in &self.angles {
            out.push(format!("sin({})", names[a]));
            out.push(format!("cos({})", names[a]));
        }
        for &a in &self.angles {
            for &i in &self.multipliers {
                out.push(format!("sin({}) {}", names[a], names[i]));
                out.push(format!("cos({}) {}", names[a], names[i]));
            }
        }
        out
    }

    fn n_extras(&self) -> usize {
        2 * self.angles.len() * (1 + self.multipliers.len())
    }

    /// `sin' = cos`, `cos' = -sin`, and a product `f(z_a) z_i` differentiates into the
    /// dictionary's own features (also when `i == a`).
    fn derivative_extras(&self, offset: usize, ops: &mut super::DerivativeOperators) -> bool {
        let nz = self.nz;
        let prod0 = offset + 2 * self.angles.len();
        let nm = self.multipliers.len();
        for (ia, &a) in self.angles.iter().enumerate() {
            let (s, c) = (offset + 2 * ia, offset + 2 * ia + 1);
            // f -> (f', sign of f', f'') as feature indices: sin' = cos, cos' = -sin, f'' = -f.
            let fs = [(s, c, 1.0), (c, s, -1.0)];
            for &(f, d1, sg) in &fs {
                ops.first[a].push((f, d1, sg));
                ops.second[a * nz + a].push((f, f, -1.0));
            }
            for (im, &i) in self.multipliers.iter().enumerate() {
                let row = |t: usize| prod0 + 2 * (ia * nm + im) + t;
                for (t, &(f, d1, sg)) in fs.iter().enumerate() {
                    let (g, g1) = (row(t), row(1 - t));
                    // d/dz_a (f z_i) = f' z_i; d/dz_i = f.
                    ops.first[a].push((g, g1, sg));
                    ops.first[i].push((g, f, 1.0));
                    // d2/dz_a2 = -g; d2/dz_a dz_i = f'.
                    ops.second[a * nz + a].push((g, g, -1.0));
                    ops.second[a * nz + i].push((g, d1, sg));
                    ops.second[i * nz + a].push((g, d1, sg));
                }
            }
        }
        true
    }

    /// `sin(z_a)`, `cos(z_a)` are atoms of `z_a`; `sin(z_a) z_i` is the product of two atoms, or
    /// the single atom `z_a sin(z_a)` when `i == a`.
    fn separable_extras(&self, _offset: usize) -> Result<Vec<Term>> {
        let waves = [Wave::Sin(1), Wave::Cos(1)];
        let wave = |w| Atom {
            power: 0,
            wave: w,
            bump: None,
        };
        let mut out = Vec::with_capacity(self.n_extras());
        for &a in &self.angles {
            for &w in &waves {
                out.push(Term::from_factors(1.0, vec![(a, wave(w))]));
            }
        }
        for &a in &self.angles {
            for &i in &self.multipliers {
                for &w in &waves {
                    let f = if i == a {
                        vec![(
                            a,
                            Atom {
                                power: 1,
                                ..wave(w)
                            },
                        )]
                    } else {
                        vec![(a, wave(w)), (i, Atom::power(1))]
                    };
                    out.push(Term::from_factors(1.0, f));
                }
            }
        }
        Ok(out)
    }

    fn eval_extras(
        &self,
        z: &[f64],
        psi: &mut [f64],
        offset: usize,
        mut jac: Option<&mut [f64]>,
        mut hess: Option<&mut [f64]>,
    ) {
        let nz = self.nz;
        let nn = nz * nz;
        let ne = self.n_extras();
        if let Some(j) = jac.as_deref_mut() {
            j[offset * nz..(offset + ne) * nz].fill(0.0);
        }
        if let Some(h) = hess.as_deref_mut() {
            h[offset * nn..(offset + ne) * nn].fill(0.0);
        }
        let prod0 = offset + 2 * self.angles.len();
        let nm = self.multipliers.len();
        for (ia, &a) in self.angles.iter().enumerate() {
            let (s, c) = z[a].sin_cos();
            // (f, f', f'') for sin and cos.
            let fs = [(s, c, -s), (c, -s, -c)];
            for (t, &(f, d1, d2)) in fs.iter().enumerate() {
                let row = offset + 2 * ia + t;
                psi[row] = f;
                if let Some(j) = jac.as_deref_mut() {
                    j[row * nz + a] = d1;
                }
                if let Some(h) = hess.as_deref_mut() {
                    h[row * nn + a * nz + a] = d2;
                }
            }
            for (im, &i) in self.multipliers.iter().enumerate() {
                for (t, &(f, d1, d2)) in fs.iter().enumerate() {
                    // g = f(z_a) z_i; accumulate (+=) so that i == a gets both terms.
                    let row = prod0 + 2 * (ia * nm + im) + t;
                    psi[row] = f * z[i];
                    if let Some(j) = jac.as_deref_mut() {
                        j[row * nz + a] += d1 * z[i];
                        j[row * nz + i] += f;
                    }
                    if let Some(h) = hess.as_deref_mut() {
                        let r = row * nn;
                        h[r + a * nz + a] += d2 * z[i];
                        h[r + a * nz + i] += d1;
                        h[r + i * nz + a] += d1;
                    }
                }
            }
        }
    }
}

impl Dictionary for Trigonometric {
    builtin_dictionary_methods!();
    fn derivative_operators(&self) -> Option<super::DerivativeOperators> {
        super::derivative_full(self, self.nz)
    }
}

#[cfg(test)]
mod tests {
    use super::super::test_util::*;
    use super::*;

    #[test]
    fn trigonometric_values() {
        let t = Trigonometric::new(5, vec![2], vec![3, 4]).unwrap();
        let z = [0.1, 0.2, 0.7, 1.5, -0.3];
        let (psi, _, _) = eval_all(&t, &z);
        let (s, c) = (0.7f64.sin(), 0.7f64.cos());
        let expect = [
            1.0,
            0.1,
            0.2,
            0.7,
            1.5,
            -0.3,
            s,
            c,
            s * 1.5,
            c * 1.5,
            s * -0.3,
            c * -0.3,
        ];
        assert_eq!(psi, expect);
    }
}
