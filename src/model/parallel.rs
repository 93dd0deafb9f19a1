//! The parallel loops of the inference kernels (LayerNorm, attention, rounding), run on the
//! OpenMP threads that oneDNN runs its matmuls on (libgomp's `GOMP_parallel`) where libgomp is
//! loaded, so that the work between two matmuls does not hand over to a second thread pool
//! (rayon's) and back: on 2 cores the two pools either slept and woke on every hand-over or,
//! spinning, took the cores from each other. Elsewhere rayon runs them.
use std::ffi::c_void;
use std::sync::OnceLock;

use rayon::prelude::*;

type Body = extern "C" fn(*mut c_void);

struct Gomp {
    _lib: libloading::Library,
    parallel: unsafe extern "C" fn(Body, *mut c_void, u32, u32),
    thread_num: unsafe extern "C" fn() -> i32,
    num_threads: unsafe extern "C" fn() -> i32,
}

static GOMP: OnceLock<Option<Gomp>> = OnceLock::new();

fn load() -> Option<Gomp> {
    // Only alongside oneDNN (which brings libgomp and whose matmuls share the threads).
    super::onednn::f32_support().ok()?;
    // SAFETY: libgomp is already loaded by oneDNN; opening it again runs no constructors.
    let lib = unsafe { libloading::Library::new("libgomp.so.1") }.ok()?;
    // SAFETY: the signatures are libgomp's (GCC ≥ 4.9) and the OpenMP API's.
    unsafe {
        let parallel = *lib.get(b"GOMP_parallel\0").ok()?;
        let thread_num = *lib.get(b"omp_get_thread_num\0").ok()?;
        let num_threads = *lib.get(b"omp_get_num_threads\0").ok()?;
        Some(Gomp {
            _lib: lib,
            parallel,
            thread_num,
            num_threads,
        })
    }
}

fn gomp() -> Option<&'static Gomp> {
    GOMP.get_or_init(load).as_ref()
}

struct Job<'a> {
    gomp: &'a Gomp,
    tasks: usize,
    f: &'a (dyn Fn(usize) + Sync),
}

extern "C" fn body(data: *mut c_void) {
    // SAFETY: `data` is the `Job` that `for_each_task` keeps alive until GOMP_parallel returns.
    let job = unsafe { &*(data as *const Job<'_>) };
    // SAFETY: plain OpenMP queries inside the parallel region.
    let (t, n) = unsafe { ((job.gomp.thread_num)(), (job.gomp.num_threads)()) };
    let (t, n) = (t.max(0) as usize, n.max(1) as usize);
    let mut i = t;
    while i < job.tasks {
        (job.f)(i);
        i += n;
    }
}

/// Runs `f(0..tasks)` in parallel, each index once (the kernels' bodies never panic: their
/// sizes are checked before they start).
pub fn for_each_task(tasks: usize, f: &(dyn Fn(usize) + Sync)) {
    match gomp() {
        Some(g) if tasks > 1 => {
            let job = Job { gomp: g, tasks, f };
            // SAFETY: `body` reads `job` only during the call, which waits for every thread.
            unsafe { (g.parallel)(body, &job as *const Job<'_> as *mut c_void, 0, 0) };
        }
        _ => (0..tasks).into_par_iter().for_each(f),
    }
}

/// A pointer that may cross threads: each task touches only its own part of the buffer.
struct Shared<T>(*mut T);
// SAFETY: the tasks write disjoint ranges (see `for_each_chunk_mut`).
unsafe impl<T: Send> Sync for Shared<T> {}

/// `f(i, chunk i)` over the chunks of `chunk` values of `dst` (the last one shorter), in
/// parallel.
pub fn for_each_chunk_mut<T: Send>(
    dst: &mut [T],
    chunk: usize,
    f: &(dyn Fn(usize, &mut [T]) + Sync),
) {
    let chunk = chunk.max(1);
    let len = dst.len();
    let ptr = Shared(dst.as_mut_ptr());
    let ptr = &ptr;
    for_each_task(len.div_ceil(chunk), &move |i| {
        let start = i * chunk;
        let n = chunk.min(len - start);
        // SAFETY: chunk i is [start, start + n) of `dst`, disjoint from every other task's,
        // and `dst` is borrowed mutably for the whole call.
        let part = unsafe { std::slice::from_raw_parts_mut(ptr.0.add(start), n) };
        f(i, part)
    });
}

/// The body of [`for_each_chunk_pair_mut`]: (chunk index, chunk of `a`, chunk of `b`).
pub type PairBody<'f, A, B> = dyn Fn(usize, &mut [A], &mut [B]) + Sync + 'f;

/// `f(i, chunk i of a, chunk i of b)` over `a` in chunks of `chunk_a` values and `b` in chunks
/// of `chunk_b` (the same number of chunks: e.g. a block's per-row parameters and its rows), in
/// parallel.
pub fn for_each_chunk_pair_mut<A: Send, B: Send>(
    a: &mut [A],
    chunk_a: usize,
    b: &mut [B],
    chunk_b: usize,
    f: &PairBody<'_, A, B>,
) {
    let (chunk_a, chunk_b) = (chunk_a.max(1), chunk_b.max(1));
    assert_eq!(
        a.len().div_ceil(chunk_a),
        b.len().div_ceil(chunk_b),
        "paired chunks"
    );
    let (len_b, ptr_b) = (b.len(), Shared(b.as_mut_ptr()));
    let ptr_b = &ptr_b;
    for_each_chunk_mut(a, chunk_a, &move |i, part_a| {
        let start = i * chunk_b;
        let n = chunk_b.min(len_b - start);
        // SAFETY: chunk i of `b` is [start, start + n), disjoint from every other task's, and
        // `b` is borrowed mutably for the whole call.
        let part_b = unsafe { std::slice::from_raw_parts_mut(ptr_b.0.add(start), n) };
        f(i, part_a, part_b)
    });
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicUsize, Ordering};

    #[test]
    fn every_task_runs_once_and_chunks_are_disjoint() {
        let counts: Vec<AtomicUsize> = (0..103).map(|_| AtomicUsize::new(0)).collect();
        for_each_task(counts.len(), &|i| {
            counts[i].fetch_add(1, Ordering::Relaxed);
        });
        assert!(counts.iter().all(|c| c.load(Ordering::Relaxed) == 1));
        // With oneDNN here (CI installs it) no task runs on a rayon worker: the loops are on
        // the OpenMP threads that run the matmuls; without it, all of them are on rayon's.
        let on_rayon: Vec<AtomicUsize> = (0..64).map(|_| AtomicUsize::new(0)).collect();
        for_each_task(on_rayon.len(), &|i| {
            let r = usize::from(rayon::current_thread_index().is_some());
            on_rayon[i].store(r, Ordering::Relaxed);
        });
        let rayon_tasks: usize = on_rayon.iter().map(|c| c.load(Ordering::Relaxed)).sum();
        match crate::model::onednn::f32_support() {
            Ok(_) => assert_eq!(rayon_tasks, 0, "tasks ran on rayon's pool beside oneDNN"),
            Err(_) => assert_eq!(rayon_tasks, on_rayon.len()),
        }
        let mut v = vec![0usize; 1000];
        for_each_chunk_mut(&mut v, 64, &|i, part| {
            for x in part.iter_mut() {
                *x += i + 1;
            }
        });
        for (j, x) in v.iter().enumerate() {
            assert_eq!(*x, j / 64 + 1, "value {j}");
        }
    }

    #[test]
    fn paired_chunks_are_the_same_index_and_disjoint() {
        // 103 rows of 5 values and their 103 parameters, 16 rows a task (the last one 7).
        let mut rows = vec![0usize; 103 * 5];
        let mut params = vec![0usize; 103];
        for_each_chunk_pair_mut(&mut params, 16, &mut rows, 16 * 5, &|i, p, r| {
            assert_eq!(r.len(), p.len() * 5);
            p.iter_mut().for_each(|x| *x += i + 1);
            r.iter_mut().for_each(|x| *x += i + 1);
        });
        for (j, x) in params.iter().enumerate() {
            assert_eq!(*x, j / 16 + 1, "parameter {j}");
        }
        for (j, x) in rows.iter().enumerate() {
            assert_eq!(*x, j / 80 + 1, "value {j}");
        }
    }
}
