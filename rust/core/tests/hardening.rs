//! Hardening of the core (issue 9): every too-large request is refused with a clear error before
//! it allocates, allocation failures are errors and not aborts, long horizons cost `O(Q^2)`
//! memory and `O(log n)` products, accumulators of different origin do not merge, and
//! non-finite results are errors.
//!
//! A counting global allocator measures the peak bytes a call allocates on the calling thread
//! and can refuse allocations above a size, to exercise the fallible paths. Tests that change the
//! process-wide memory limit, or rely on its default, hold `LIMIT_LOCK`.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Mutex, MutexGuard};

use faer::linalg::solvers::DenseSolveCore;
use faer::{c64, Mat, MatRef};
use koopfast::data::{Data, Trajectory};
use koopfast::dictionary::{AnyDictionary, Polynomial, RadialBasis, RbfKind};
use koopfast::edmd::{fit, EdmdFit, GramSums};
use koopfast::eigen_sensitivity::{paper_tensors, power_delta, EigenSensitivity};
use koopfast::guard;
use koopfast::linalg::Regularization;
use koopfast::noise::NoiseModel;
use koopfast::sensitivity::{delta_koopman, noise_ensemble};
use koopfast::spectrum::Spectrum;
use koopfast::KoopError;

// ---------------------------------------------------------------------------------------------
// A counting allocator
// ---------------------------------------------------------------------------------------------

struct Counting;

/// Allocations above this many bytes fail (return null), on every thread.
static FAIL_ABOVE: AtomicUsize = AtomicUsize::new(usize::MAX);

thread_local! {
    static LIVE: Cell<i64> = const { Cell::new(0) };
    static PEAK: Cell<i64> = const { Cell::new(0) };
}

fn track(delta: i64) {
    let _ = LIVE.try_with(|l| {
        let v = l.get() + delta;
        l.set(v);
        let _ = PEAK.try_with(|p| p.set(p.get().max(v)));
    });
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        if l.size() > FAIL_ABOVE.load(Ordering::Relaxed) {
            return std::ptr::null_mut();
        }
        let p = unsafe { System.alloc(l) };
        if !p.is_null() {
            track(l.size() as i64);
        }
        p
    }
    unsafe fn alloc_zeroed(&self, l: Layout) -> *mut u8 {
        if l.size() > FAIL_ABOVE.load(Ordering::Relaxed) {
            return std::ptr::null_mut();
        }
        let p = unsafe { System.alloc_zeroed(l) };
        if !p.is_null() {
            track(l.size() as i64);
        }
        p
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) };
        track(-(l.size() as i64));
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, new: usize) -> *mut u8 {
        if new > FAIL_ABOVE.load(Ordering::Relaxed) {
            return std::ptr::null_mut();
        }
        let q = unsafe { System.realloc(p, l, new) };
        if !q.is_null() {
            track(new as i64 - l.size() as i64);
        }
        q
    }
}

#[global_allocator]
static ALLOC: Counting = Counting;

/// Runs `f` and returns its result with the peak of bytes it held at once on this thread.
fn peak_bytes<T>(f: impl FnOnce() -> T) -> (T, usize) {
    let start = LIVE.with(|l| l.get());
    PEAK.with(|p| p.set(start));
    let r = f();
    let peak = PEAK.with(|p| p.get()) - start;
    (r, peak.max(0) as usize)
}

static LIMIT_LOCK: Mutex<()> = Mutex::new(());

/// Serializes the tests that touch the memory limit and restores the default when dropped.
struct Limit(#[allow(dead_code)] MutexGuard<'static, ()>);

impl Limit {
    fn default_limit() -> Self {
        let g = LIMIT_LOCK.lock().unwrap_or_else(|e| e.into_inner());
        guard::set_memory_limit(guard::DEFAULT_MEMORY_LIMIT).unwrap();
        Limit(g)
    }
}

impl Drop for Limit {
    fn drop(&mut self) {
        FAIL_ABOVE.store(usize::MAX, Ordering::Relaxed);
        guard::set_memory_limit(guard::DEFAULT_MEMORY_LIMIT).unwrap();
    }
}

// ---------------------------------------------------------------------------------------------
// Data
// ---------------------------------------------------------------------------------------------

struct Lcg(u64);

impl Lcg {
    fn next(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
    fn vec(&mut self, n: usize, lo: f64, hi: f64) -> Vec<f64> {
        (0..n).map(|_| lo + (hi - lo) * self.next()).collect()
    }
    fn mat(&mut self, r: usize, c: usize, lo: f64, hi: f64) -> Mat<f64> {
        Mat::from_fn(r, c, |_, _| lo + (hi - lo) * self.next())
    }
}

/// Owned random trajectory data (x: len x nx, u: len x nu).
struct Owned {
    x: Vec<f64>,
    u: Vec<f64>,
    len: usize,
    nx: usize,
    nu: usize,
}

impl Owned {
    fn random(len: usize, nx: usize, nu: usize, seed: u64) -> Self {
        let mut r = Lcg(seed);
        Owned {
            x: r.vec(len * nx, -1.0, 1.0),
            u: r.vec(len * nu, -1.0, 1.0),
            len,
            nx,
            nu,
        }
    }
    fn data(&self) -> Data<'_> {
        Data::new(
            self.nx,
            self.nu,
            vec![Trajectory {
                x: &self.x,
                u: &self.u,
                len: self.len,
            }],
        )
        .unwrap()
    }
}

fn poly(nz: usize, degree: usize) -> AnyDictionary {
    Polynomial::new(nz, degree).unwrap().into()
}

const PINV: Regularization = Regularization::Pinv { rcond: 1e-12 };

fn message(e: &KoopError) -> String {
    e.to_string()
}

// ---------------------------------------------------------------------------------------------
// 1. The resource guard
// ---------------------------------------------------------------------------------------------

#[test]
fn fit_at_q_41664_is_refused_before_allocating() {
    let _l = Limit::default_limit();
    // The reproducer: 60 states and 1 input, Polynomial(3): Q = C(64, 3) = 41,664, whose
    // G and A alone are 13.9 GB each (the process was OOM-killed at 24 GB).
    let d = Owned::random(50, 60, 1, 1);
    let dict = poly(61, 3);
    assert_eq!(koopfast::dictionary::Dictionary::n_features(&dict), 41_664);
    let data = d.data();
    let (r, peak) = peak_bytes(|| fit(&dict, &data, PINV));
    let e = r.unwrap_err();
    eprintln!("Q = 41664: {e} (peak {peak} bytes)");
    assert!(matches!(e, KoopError::ResourceLimit(_)), "{e:?}");
    let m = message(&e);
    assert!(m.contains("Q = 41664") && m.contains("4.00 GiB"), "{m}");
    assert!(peak < 1 << 20, "refusing allocated {peak} bytes");
    // The accumulator alone is refused too (the binding's chunked path).
    let e = GramSums::new(41_664).unwrap_err();
    assert!(matches!(e, KoopError::ResourceLimit(_)) && message(&e).contains("Q = 41664"));
}

#[test]
fn polynomial_40_on_three_coordinates_is_refused() {
    let _l = Limit::default_limit();
    // Q = C(43, 3) = 12,341: 2.4 GB of [G | A] per task, and ~14 GB of Q x Q algebra after it.
    let d = Owned::random(50, 2, 1, 2);
    let dict = poly(3, 40);
    let data = d.data();
    let (r, peak) = peak_bytes(|| fit(&dict, &data, PINV));
    let e = r.unwrap_err();
    eprintln!("Polynomial(40): {e}");
    assert!(matches!(e, KoopError::ResourceLimit(_)) && message(&e).contains("Q = 12341"));
    assert!(peak < 1 << 20);
}

#[test]
fn the_limit_is_configurable_at_run_time() {
    let _l = Limit::default_limit();
    let small = Owned::random(300, 2, 1, 3); // Q = 10
    let big = Owned::random(300, 4, 1, 4); // Q = 56
    let (p10, p56) = (poly(3, 2), poly(5, 3));
    guard::set_memory_limit(200 << 10).unwrap();
    assert_eq!(guard::memory_limit().unwrap(), 200 << 10);
    assert!(fit(&p10, &small.data(), PINV).is_ok());
    let e = fit(&p56, &big.data(), PINV).unwrap_err();
    assert!(matches!(e, KoopError::ResourceLimit(_)), "{e:?}");
    assert!(message(&e).contains("200.0 KiB") && message(&e).contains("Q = 56"));
    guard::set_memory_limit(usize::MAX).unwrap();
    assert!(fit(&p56, &big.data(), PINV).is_ok());
    assert!(matches!(
        guard::set_memory_limit(0),
        Err(KoopError::InvalidArgument(_))
    ));
}

/// Run by `the_limit_is_read_from_the_environment` in a child process (the variable is read once
/// per process).
#[test]
#[ignore]
fn environment_child() {
    // Run only by `the_limit_is_read_from_the_environment`, which sets the variable: run alone,
    // it fails instead of passing without checking anything.
    let expect = std::env::var("HARDENING_CHILD_EXPECT")
        .expect("environment_child is run by the_limit_is_read_from_the_environment");
    if expect == "bad" {
        let e = guard::memory_limit().unwrap_err();
        assert!(message(&e).contains("KOOPFAST_MEMORY_LIMIT"), "{e}");
        let d = Owned::random(100, 2, 1, 5);
        let e = fit(&poly(3, 2), &d.data(), PINV).unwrap_err();
        assert!(matches!(e, KoopError::InvalidArgument(_)), "{e:?}");
    } else {
        assert_eq!(guard::memory_limit().unwrap(), 200 << 10);
        let d = Owned::random(300, 4, 1, 5);
        let e = fit(&poly(5, 3), &d.data(), PINV).unwrap_err();
        assert!(matches!(e, KoopError::ResourceLimit(_)), "{e:?}");
    }
}

#[test]
fn the_limit_is_read_from_the_environment() {
    for (value, expect) in [("200K", "200K"), ("200 KiB", "200K"), ("lots", "bad")] {
        let out = std::process::Command::new(std::env::current_exe().unwrap())
            .args([
                "--exact",
                "environment_child",
                "--ignored",
                "--test-threads=1",
            ])
            .env(guard::MEMORY_LIMIT_ENV, value)
            .env("HARDENING_CHILD_EXPECT", expect)
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.status.success() && text.contains("1 passed"),
            "{value:?}: {text}{}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
}

#[test]
fn allocation_failures_are_errors_not_aborts() {
    let _l = Limit::default_limit();
    guard::set_memory_limit(usize::MAX).unwrap();
    FAIL_ABOVE.store(256 << 20, Ordering::Relaxed);
    // 288 MB per sum: the guard lets it through, the allocator refuses.
    let e = GramSums::new(6000).unwrap_err();
    assert!(matches!(e, KoopError::ResourceLimit(_)), "{e:?}");
    assert!(message(&e).contains("allocating"), "{e}");
    // Per-task buffers inside the parallel pass: the ensemble's S x Q (3 nz) sums and its draws.
    let d = Owned::random(2000, 2, 1, 6);
    let (dict, data) = (poly(3, 3), d.data());
    let f = fit(&dict, &data, PINV).unwrap();
    let noise = NoiseModel::Gaussian {
        mean: vec![0.0; 2],
        std: vec![0.01; 2],
    };
    let e = noise_ensemble(&dict, &data, &f, &noise, 2_000_000, 1).unwrap_err();
    assert!(matches!(e, KoopError::ResourceLimit(_)), "{e:?}");
    // Back to normal: the same calls work at sane sizes.
    FAIL_ABOVE.store(usize::MAX, Ordering::Relaxed);
    assert_eq!(
        noise_ensemble(&dict, &data, &f, &noise, 4, 1)
            .unwrap()
            .len(),
        4
    );
}

#[test]
fn huge_ensembles_are_refused_naming_n_samples() {
    let _l = Limit::default_limit();
    let d = Owned::random(2000, 2, 1, 7);
    let (dict, data) = (poly(3, 3), d.data());
    let f = fit(&dict, &data, PINV).unwrap();
    let noise = NoiseModel::Uniform {
        low: vec![0.0; 2],
        high: vec![0.1; 2],
    };
    let (r, peak) = peak_bytes(|| noise_ensemble(&dict, &data, &f, &noise, 1_000_000_000, 0));
    let e = r.unwrap_err();
    eprintln!("n_samples = 1e9: {e}");
    assert!(matches!(e, KoopError::ResourceLimit(_)));
    assert!(message(&e).contains("n_samples = 1000000000"), "{e}");
    assert!(peak < 1 << 20);
}

// ---------------------------------------------------------------------------------------------
// 2. Long horizons
// ---------------------------------------------------------------------------------------------

/// `((1 + d)^n - 1) / d = sum_{k>=1} C(n, k) d^(k-1)` for real `d` with `n |d|` moderate.
fn binomial_series(d: f64, n: f64) -> f64 {
    let (mut term, mut s) = (n, n);
    for k in 1..500 {
        let k = k as f64;
        term *= d * (n - k) / (k + 1.0);
        s += term;
        if term.abs() < 1e-20 * s.abs() {
            break;
        }
    }
    s
}

/// `(a^n - b^n) / (a - b)` for real `a`, `b`, independently of the library: the binomial series
/// for near-equal values, `powf` otherwise.
fn divided_reference(a: f64, b: f64, n: u64) -> f64 {
    let (a, b) = if a.abs() > b.abs() { (b, a) } else { (a, b) };
    let nf = n as f64;
    let d = (a - b) / b;
    if a == b {
        nf * b.powf(nf - 1.0)
    } else if nf * d.abs() < 4.0 {
        b.powf(nf - 1.0) * binomial_series(d, nf)
    } else {
        let pw = |x: f64| {
            let m = x.abs().powf(nf);
            if x < 0.0 && n % 2 == 1 {
                -m
            } else {
                m
            }
        };
        (pw(a) - pw(b)) / (a - b)
    }
}

fn rel(a: MatRef<'_, f64>, b: MatRef<'_, f64>) -> f64 {
    let mut num = 0.0f64;
    let mut den = 0.0f64;
    for j in 0..a.ncols() {
        for i in 0..a.nrows() {
            num = num.max((a[(i, j)] - b[(i, j)]).abs());
            den = den.max(b[(i, j)].abs());
        }
    }
    num / den
}

/// `d(K^n) B` for a diagonal `K = diag(l)`: `(dK o Dn) B`, `Dn_jk = (l_j^n - l_k^n) / (l_j - l_k)`.
fn diagonal_reference(l: &[f64], dk: &Mat<f64>, sel: &[usize], n: u64) -> Mat<f64> {
    Mat::from_fn(l.len(), sel.len(), |j, c| {
        let k = sel[c];
        dk[(j, k)] * divided_reference(l[j], l[k], n)
    })
}

fn diag(l: &[f64]) -> Mat<f64> {
    Mat::from_fn(l.len(), l.len(), |i, j| if i == j { l[i] } else { 0.0 })
}

fn columns(q: usize, sel: &[usize]) -> Mat<f64> {
    Mat::from_fn(q, sel.len(), |i, c| if i == sel[c] { 1.0 } else { 0.0 })
}

#[test]
fn power_delta_long_horizons_against_closed_form() {
    // Unit and near-unit eigenvalues (so that K^n neither vanishes nor explodes), a repeated
    // one and near-equal pairs; d(K^n) on the repeated eigenvalue 1 is exactly n dK.
    let l = [1.0, 1.0, 1.0 - 1e-7, 1.0 - 1.1e-7, -(1.0 - 1e-7), 0.5];
    let q = l.len();
    let dk = Lcg(8).mat(q, q, -1.0, 1.0);
    let sel = [0, 1, 2, 4];
    let b = columns(q, &sel);
    for n in [3u64, 40, 10_000_000, 1 << 40] {
        let (r, peak) =
            peak_bytes(|| power_delta(diag(&l).as_ref(), dk.as_ref(), b.as_ref(), n as usize));
        let got = r.unwrap();
        let want = diagonal_reference(&l, &dk, &sel, n);
        let e = rel(got.as_ref(), want.as_ref());
        // Binary powering is backward stable: its error is the conditioning n eps of l -> l^n.
        let tol = 1e-12 + 16.0 * n as f64 * f64::EPSILON;
        eprintln!("power_delta n = {n}: rel err {e:.1e} (tol {tol:.1e}), peak {peak} B");
        assert!(e < tol, "n = {n}: {e:e}");
        assert!(peak < 64 << 10, "n = {n}: {peak} bytes");
        // The repeated unit eigenvalue: exactly n dK (integers below 2^53).
        assert_eq!(got[(0, 1)], n as f64 * dk[(0, 1)]);
    }
}

#[test]
fn power_delta_memory_does_not_grow_with_the_horizon() {
    // The reproducer: horizon 10^7 kept every power (Q x nz each: 4.8 GB at Q = 20).
    let q = 20;
    let mut r = Lcg(9);
    let k = r.mat(q, q, -1.0, 1.0) * faer::Scale(0.9 / q as f64);
    let dk = r.mat(q, q, -1.0, 1.0);
    let b = columns(q, &[1, 2, 3]);
    // The GEMM backend's one-off per-thread buffer is not the horizon's (see the test below).
    let _ = &k * &k;
    let (p, peak) = peak_bytes(|| power_delta(k.as_ref(), dk.as_ref(), b.as_ref(), 10_000_000));
    assert!(p
        .unwrap()
        .col_iter()
        .all(|c| c.iter().all(|v| v.is_finite())));
    eprintln!("power_delta(10^7) at Q = 20: peak {peak} bytes");
    assert!(peak < 256 << 10, "{peak}");
}

#[test]
fn the_gemm_buffer_of_a_fresh_thread_is_small() {
    // faer's x86 GEMM backend allocates a thread-local packing buffer at a thread's first GEMM:
    // 2 x L3, with L3 read from /sys (its "std" feature, which faer's "rayon" turns on): 960 MiB
    // per thread on a VM reporting a 480 MiB L3, fatal under an address-space limit. koopfast's
    // patch (rust/vendor/private-gemm-x86) caps that L3 at 16 MiB: at most 2 x 16 MiB.
    let peak = std::thread::spawn(|| {
        let a = Mat::from_fn(64, 64, |i, j| (i + 2 * j) as f64);
        let (p, peak) = peak_bytes(|| &a * &a);
        assert!(p[(1, 1)].is_finite());
        peak
    })
    .join()
    .unwrap();
    eprintln!("first 64 x 64 GEMM on a fresh thread: {peak} bytes allocated");
    assert!(peak <= (32 << 20) + (1 << 20), "{peak} bytes");
}

#[test]
fn modal_horizon_beyond_u32_against_closed_form() {
    // n = 2^32 + 2 used to be computed as n = 2 (a u32 exponent), and near-equal eigenvalues
    // looped n times.
    let n: u64 = (1 << 32) + 2;
    let l = [
        1.0,
        1.0 - 2f64.powi(-31),
        1.0 - 2f64.powi(-30),
        -(1.0 - 2f64.powi(-31)),
        0.5,
    ];
    let q = l.len();
    let dk = Lcg(10).mat(q, q, -1.0, 1.0);
    let spec = Spectrum::new(diag(&l).as_ref()).unwrap();
    // Sorted by modulus: map back to l's order to build the reference in the spectrum's basis.
    let order: Vec<usize> = spec
        .eigenvalues
        .iter()
        .map(|e| {
            l.iter()
                .position(|&v| (v - e.re).abs() < 1e-15 && e.im == 0.0)
                .unwrap()
        })
        .collect();
    let es = EigenSensitivity::new(&spec, dk.as_ref(), 0.0).unwrap();
    let sel = [0, 1, 2, 3];
    let t = std::time::Instant::now();
    let got = es.horizon_error_matrix(&spec, &sel, n as usize).unwrap();
    let took = t.elapsed();
    // For a diagonal K the eigenvectors are unit vectors (up to order and sign), so
    // d(K^n) B = (dK o Dn) B in the original basis.
    let want = diagonal_reference(&l, &dk, &sel, n);
    let e = rel(got.as_ref(), want.as_ref());
    eprintln!("modal horizon 2^32 + 2: rel err {e:.1e} in {took:?} (order {order:?})");
    assert!(e < 1e-9, "{e:e}");
    // The exact power sum by squaring agrees (independent algorithm; error n eps).
    let p = power_delta(
        diag(&l).as_ref(),
        dk.as_ref(),
        columns(q, &sel).as_ref(),
        n as usize,
    )
    .unwrap();
    let ep = rel(p.as_ref(), want.as_ref());
    eprintln!("power_delta 2^32 + 2: rel err {ep:.1e}");
    assert!(ep < 16.0 * n as f64 * f64::EPSILON);
}

#[test]
fn modal_and_squaring_agree_on_a_dense_k() {
    // Non-normal K with separated eigenvalues inside the unit disk, one on the circle.
    let q = 6;
    let mut r = Lcg(11);
    let t = Mat::<f64>::identity(q, q) + r.mat(q, q, -0.3, 0.3);
    let ti = t.as_ref().partial_piv_lu().inverse();
    let l = [1.0, 0.999, 0.99, -0.98, 0.5, 0.2];
    let k = &t * diag(&l) * &ti;
    let dk = r.mat(q, q, -1.0, 1.0);
    let sel = [1, 2, 5];
    let spec = Spectrum::new(k.as_ref()).unwrap();
    let es = EigenSensitivity::new(&spec, dk.as_ref(), 1e-8).unwrap();
    for n in [1usize, 7, 1000, 1_000_000] {
        let m = es.horizon_error_matrix(&spec, &sel, n).unwrap();
        let p = power_delta(k.as_ref(), dk.as_ref(), columns(q, &sel).as_ref(), n).unwrap();
        let e = rel(m.as_ref(), p.as_ref());
        eprintln!("modal vs power sum, n = {n}: {e:.1e}");
        assert!(
            e < 1e-9 + 64.0 * n as f64 * f64::EPSILON * spec.condition,
            "n = {n}: {e:e}"
        );
    }
}

#[test]
fn horizon_overflow_is_an_error_naming_the_horizon() {
    let l = [1.5, 0.9, 0.3];
    let dk = Lcg(12).mat(3, 3, -1.0, 1.0);
    let b = columns(3, &[0, 1]);
    let e = power_delta(diag(&l).as_ref(), dk.as_ref(), b.as_ref(), 10_000).unwrap_err();
    assert!(
        matches!(e, KoopError::Numerical(_)) && message(&e).contains("n = 10000"),
        "{e}"
    );
    let spec = Spectrum::new(diag(&l).as_ref()).unwrap();
    let es = EigenSensitivity::new(&spec, dk.as_ref(), 1e-8).unwrap();
    let e = es.horizon_error_matrix(&spec, &[0, 1], 10_000).unwrap_err();
    assert!(
        matches!(e, KoopError::Numerical(_)) && message(&e).contains("n = 10000"),
        "{e}"
    );
    // Just below the overflow both are finite and agree.
    let m = es.horizon_error_matrix(&spec, &[0, 1], 1000).unwrap();
    let p = power_delta(diag(&l).as_ref(), dk.as_ref(), b.as_ref(), 1000).unwrap();
    assert!(rel(m.as_ref(), p.as_ref()) < 1e-10);
    // Out-of-range selections are errors, not panics.
    assert!(matches!(
        es.horizon_error_matrix(&spec, &[0, 3], 2),
        Err(KoopError::InvalidArgument(_))
    ));
    assert!(matches!(
        es.modal_error_matrix(&spec, &[0, 1], &[5]),
        Err(KoopError::InvalidArgument(_))
    ));
}

// ---------------------------------------------------------------------------------------------
// 3. Merge validation
// ---------------------------------------------------------------------------------------------

fn accumulated(dict: &AnyDictionary, d: &Owned) -> GramSums {
    let q = koopfast::dictionary::Dictionary::n_features(dict);
    let mut a = GramSums::new(q).unwrap();
    a.accumulate(dict, &d.data()).unwrap();
    a
}

#[test]
fn accumulators_of_another_dictionary_or_layout_do_not_merge() {
    let d = Owned::random(400, 2, 1, 13);
    let poly2 = poly(3, 2); // Q = 10
    let rbf: AnyDictionary =
        RadialBasis::new(3, Lcg(14).vec(18, -1.0, 1.0), 6, RbfKind::ThinPlate, 1.0)
            .unwrap()
            .into(); // Q = 1 + 3 + 6 = 10
    let mut a = accumulated(&poly2, &d);
    let e = a.merge(&accumulated(&rbf, &d)).unwrap_err();
    assert!(
        matches!(e, KoopError::InvalidArgument(_)) && message(&e).contains("dictionary differs"),
        "{e}"
    );
    // Same dictionary and Q, other split of z into states and inputs.
    let d12 = Owned::random(400, 1, 2, 15);
    let e = a.merge(&accumulated(&poly2, &d12)).unwrap_err();
    assert!(
        message(&e).contains("nx = 2 vs 1") && message(&e).contains("nu = 1 vs 2"),
        "{e}"
    );
    // Other centers: another dictionary.
    let rbf2: AnyDictionary =
        RadialBasis::new(3, Lcg(16).vec(18, -1.0, 1.0), 6, RbfKind::ThinPlate, 1.0)
            .unwrap()
            .into();
    assert!(accumulated(&rbf, &d)
        .merge(&accumulated(&rbf2, &d))
        .is_err());
    // Accumulating other data into a bound accumulator is refused the same way.
    assert!(a.accumulate(&poly2, &d12.data()).is_err());
    assert!(a.accumulate(&rbf, &d.data()).is_err());
    // Failed merges left the sums alone; a matching merge works and equals one-shot sums.
    let b = accumulated(&poly2, &d);
    a.merge(&b).unwrap();
    assert_eq!(a.n_pairs, 2 * 399);
    let once = accumulated(&poly2, &d);
    assert!(rel(a.g_sum.as_ref(), (&once.g_sum * faer::Scale(2.0)).as_ref()) < 1e-14);
    // An empty accumulator merges with anything and takes its identity.
    let mut empty = GramSums::new(10).unwrap();
    empty.merge(&b).unwrap();
    assert_eq!(empty.identity, b.identity);
    // The identity travels with a copied state; sums without one do not mix with known ones.
    let restored = GramSums {
        g_sum: b.g_sum.clone(),
        a_sum: b.a_sum.clone(),
        n_pairs: b.n_pairs,
        identity: b.identity,
    };
    a.merge(&restored).unwrap();
    let anonymous = GramSums {
        identity: None,
        ..restored
    };
    assert!(matches!(
        a.merge(&anonymous),
        Err(KoopError::InvalidArgument(_))
    ));
}

#[test]
fn the_gram_accumulator_owns_its_dictionary_and_layout() {
    use koopfast::edmd::GramAccumulator;
    let d = Owned::random(400, 2, 1, 17);
    let poly2 = poly(3, 2);
    // The dictionary must take z = [x, u].
    let e = GramAccumulator::new(&poly2, 1, 1).unwrap_err();
    assert!(matches!(e, KoopError::Shape(_)) && message(&e).contains("nx + nu = 1 + 1"));
    let mut acc = GramAccumulator::new(&poly2, 2, 1).unwrap();
    acc.accumulate(&d.data()).unwrap();
    assert_eq!(acc.n_pairs(), 399);
    // Chunks of another layout are refused before any sum is formed.
    let d12 = Owned::random(50, 1, 2, 18);
    let e = acc.accumulate(&d12.data()).unwrap_err();
    assert!(
        message(&e).contains("chunks must have nx = 2 and nu = 1"),
        "{e}"
    );
    // An empty accumulator of another layout or dictionary does not merge either.
    let rbf: AnyDictionary =
        RadialBasis::new(3, Lcg(14).vec(18, -1.0, 1.0), 6, RbfKind::ThinPlate, 1.0)
            .unwrap()
            .into(); // Q = 10, as poly2
    let empty_rbf = GramAccumulator::new(&rbf, 2, 1).unwrap();
    let e = acc.merge(&empty_rbf).unwrap_err();
    assert!(message(&e).contains("dictionary differs"), "{e}");
    let e = acc
        .merge(&GramAccumulator::new(&poly2, 1, 2).unwrap())
        .unwrap_err();
    assert!(message(&e).contains("nx = 2 vs 1"), "{e}");
    // to_model equals the one-shot fit of the same data.
    let m = acc.to_model(PINV, Some(&d.data())).unwrap();
    let once = fit(&poly2, &d.data(), PINV).unwrap();
    assert!(rel(m.koopman().as_ref(), once.k.as_ref()) < 1e-12);
    // A saved state: restored with its identity; one of another layout is refused; one saved
    // without an identity (an older state, saved beside its dictionary) takes the dictionary's.
    let s = acc.sums();
    let id = s.identity;
    let restored = GramAccumulator::from_state(
        &poly2,
        2,
        1,
        s.g_sum.clone(),
        s.a_sum.clone(),
        s.n_pairs,
        id,
    )
    .unwrap();
    assert_eq!(restored.sums().identity, id);
    let e = GramAccumulator::from_state(
        &poly2,
        1,
        2,
        s.g_sum.clone(),
        s.a_sum.clone(),
        s.n_pairs,
        id,
    )
    .unwrap_err();
    assert!(
        message(&e).contains("nx = 2 vs 1") || message(&e).contains("nx = 1 vs 2"),
        "{e}"
    );
    let mut old = GramAccumulator::from_state(
        &poly2,
        2,
        1,
        s.g_sum.clone(),
        s.a_sum.clone(),
        s.n_pairs,
        None,
    )
    .unwrap();
    old.merge(&restored).unwrap();
    assert_eq!(old.n_pairs(), 2 * 399);
    let e = GramAccumulator::from_state(&poly2, 2, 1, Mat::zeros(3, 3), Mat::zeros(3, 3), 0, None)
        .unwrap_err();
    assert!(
        matches!(e, KoopError::Shape(_)) && message(&e).contains("(10, 10)"),
        "{e}"
    );
}

#[test]
fn fingerprints_distinguish_hyperparameters() {
    use koopfast::dictionary::{Concat, Trigonometric};
    use koopfast::identity::dictionary_fingerprint as fp;
    let t1: AnyDictionary = Trigonometric::new(5, vec![2], vec![3, 4]).unwrap().into();
    let t2: AnyDictionary = Trigonometric::new(5, vec![2], vec![4, 3]).unwrap().into();
    let g1: AnyDictionary = RadialBasis::new(2, vec![0.0, 1.0], 1, RbfKind::Gaussian, 1.0)
        .unwrap()
        .into();
    let g2: AnyDictionary = RadialBasis::new(2, vec![0.0, 1.0], 1, RbfKind::Gaussian, 2.0)
        .unwrap()
        .into();
    let g3: AnyDictionary = RadialBasis::new(2, vec![-0.0, 1.0], 1, RbfKind::Gaussian, 1.0)
        .unwrap()
        .into();
    let c1: AnyDictionary = Concat::new(vec![poly(2, 2), g1.clone()]).unwrap().into();
    let c2: AnyDictionary = Concat::new(vec![g1.clone(), poly(2, 2)]).unwrap().into();
    assert_eq!(fp(&poly(3, 2)), fp(&poly(3, 2)));
    assert_ne!(fp(&poly(3, 2)), fp(&poly(3, 3)));
    assert_ne!(fp(&poly(3, 2)), fp(&poly(2, 2)));
    assert_ne!(fp(&t1), fp(&t2));
    assert_ne!(fp(&g1), fp(&g2));
    assert_eq!(fp(&g1), fp(&g3), "-0.0 and 0.0 are the same center");
    assert_ne!(fp(&c1), fp(&c2));
    assert_eq!(fp(&c1), fp(&c1.clone()));
}

// ---------------------------------------------------------------------------------------------
// 4. No silent wrong numbers
// ---------------------------------------------------------------------------------------------

#[test]
fn paper_tensors_refuse_near_repeated_and_near_defective_spectra() {
    let mut r = Lcg(17);
    let t = Mat::<f64>::identity(3, 3) + r.mat(3, 3, -0.3, 0.3);
    let ti = t.as_ref().partial_piv_lu().inverse();
    // The issue: entries near 1e15 for (nearly) repeated eigenvalues.
    let k = &t * diag(&[0.5, 0.5 + 1e-13, 0.2]) * &ti;
    let spec = Spectrum::new(k.as_ref()).unwrap();
    let e = paper_tensors(&spec, 6, 1e-8).unwrap_err();
    assert!(matches!(e, KoopError::NearRepeatedEigenvalues(_)), "{e:?}");
    // Separated eigenvalues, nearly parallel eigenvectors.
    let mut nd = diag(&[0.5, 0.9]);
    nd[(0, 1)] = 1e13;
    let spec = Spectrum::new(nd.as_ref()).unwrap();
    assert!(spec.condition > 1e12);
    let e = paper_tensors(&spec, 6, 1e-8).unwrap_err();
    assert!(matches!(e, KoopError::NearRepeatedEigenvalues(_)), "{e:?}");
    // A well-conditioned spectrum passes, with entries of a sane size.
    let k = &t * diag(&[0.9, 0.5, 0.2]) * &ti;
    let spec = Spectrum::new(k.as_ref()).unwrap();
    let (_, cxi, _) = paper_tensors(&spec, 6, 1e-8).unwrap();
    assert!(cxi.iter().all(|v: &c64| v.norm() < 1e3));
}

#[test]
fn non_finite_results_are_errors() {
    // K = pinv(G) A overflowing: G of a tiny scale, fully kept with rcond = 0.
    let g = diag(&[1e-300, 1e-305]);
    let a = Mat::from_fn(2, 2, |_, _| 1e10);
    let e = EdmdFit::from_gram(g, a, 10, Regularization::Pinv { rcond: 0.0 }).unwrap_err();
    assert!(
        matches!(e, KoopError::Numerical(_)) && message(&e).contains("K = pinv(G) A"),
        "{e}"
    );

    let d = Owned::random(600, 2, 1, 18);
    let (dict, data) = (poly(3, 3), d.data());
    let f = fit(&dict, &data, PINV).unwrap();
    // dK from a finite but huge perturbation overflows (in dK itself, or in the perturbed Gram
    // matrix whose rank it reports).
    for (scale, what) in [(1e306, "dK"), (1e300, "perturbed Gram")] {
        let dx = vec![scale; d.len * 2];
        let e = delta_koopman(&dict, &data, &f, &[&dx]).unwrap_err();
        assert!(
            matches!(e, KoopError::NonFinite(_)) && message(&e).contains(what),
            "{scale}: {e}"
        );
    }
    // Ensemble members from huge (finite) noise.
    let noise = NoiseModel::Gaussian {
        mean: vec![0.0; 2],
        std: vec![1e308; 2],
    };
    let e = noise_ensemble(&dict, &data, &f, &noise, 3, 0).unwrap_err();
    assert!(
        matches!(e, KoopError::NonFinite(_)) && message(&e).contains("ensemble"),
        "{e}"
    );
    // Eigen-sensitivities of a huge dK are refused, never returned as inf.
    let spec = Spectrum::new(f.k.as_ref()).unwrap();
    let huge = Mat::from_fn(f.k.nrows(), f.k.ncols(), |_, _| 1e307);
    match EigenSensitivity::new(&spec, huge.as_ref(), 1e-8) {
        Err(e) => assert!(matches!(
            e,
            KoopError::Numerical(_) | KoopError::NearRepeatedEigenvalues(_)
        )),
        Ok(es) => {
            let m = es.modal_error_matrix(&spec, &[1, 2], &[0, 1]);
            assert!(m.map_or(true, |m| m
                .col_iter()
                .all(|c| c.iter().all(|v| v.is_finite()))));
        }
    }
}
