//! Core objects that take updates (the accumulators) live behind a mutex in a frozen class, so
//! one Python object may be used from many threads without "Already borrowed" errors.

use std::sync::{Mutex, MutexGuard};

use pyo3::prelude::*;

use crate::errors::{run, KoopfastError};

/// The guarded value. A panic inside the lock only ever happens between whole updates (the
/// sums stay valid), so a poisoned lock is taken over.
pub fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// Adds `other`'s sums to `own` with `merge`, without the GIL; merging an accumulator with
/// itself (which would count its pairs twice) is refused.
pub fn merge_into<T, F>(py: Python<'_>, own: &Mutex<T>, other: &Mutex<T>, merge: F) -> PyResult<()>
where
    T: Clone + Send + Sync,
    F: Send + FnOnce(&mut T, &T) -> koopfast::Result<()>,
{
    if std::ptr::eq(own, other) {
        return Err(KoopfastError::new_err(
            "cannot merge an accumulator with itself (its pairs would count twice)",
        ));
    }
    let theirs = lock(other).clone();
    run(py, || merge(&mut lock(own), &theirs))
}
