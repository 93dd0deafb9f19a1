//! What scoring a batch allocates, counted by this test binary's global allocator: with the
//! default model's two test-time views, `RewardModel::score_batch` keeps the batch's frame
//! tokens and a working set bounded by one frame chunk and one temporal block — it copies
//! neither the batch's frames whole nor its tokens (the server's peak memory for a
//! VMPC-shaped request, README "Measured"). One test in this binary, so nothing else
//! allocates while it counts.
mod common;

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering::Relaxed};

use adapt2reward::config::Precision;
use adapt2reward::model::batch::BatchRequest;
use adapt2reward::paths;
use adapt2reward::RewardModel;
use candle_core::Device;

struct Counting;

static LIVE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

fn grew(size: usize) {
    let now = LIVE.fetch_add(size, Relaxed) + size;
    PEAK.fetch_max(now, Relaxed);
}

// SAFETY: every call is passed on to the system allocator unchanged; only sizes are counted.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let p = unsafe { System.alloc(layout) };
        if !p.is_null() {
            grew(layout.size());
        }
        p
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        let p = unsafe { System.alloc_zeroed(layout) };
        if !p.is_null() {
            grew(layout.size());
        }
        p
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) };
        LIVE.fetch_sub(layout.size(), Relaxed);
    }
}

#[global_allocator]
static COUNTING: Counting = Counting;

fn score(model: &mut RewardModel, images: &[f32]) -> Vec<f32> {
    let requests = [BatchRequest {
        instruction: "closing drawer",
        images,
    }];
    let (results, _) = model.score_batch(&requests, &|_| false).expect("batch");
    let Some(Some(Ok(scores))) = results.into_iter().next() else {
        panic!("not scored");
    };
    scores.iter().map(|s| s.reward).collect()
}

/// Scores `images` as one request, returning the rewards and the peak bytes allocated above
/// what was live before.
fn score_counted(model: &mut RewardModel, images: &[f32]) -> (Vec<f32>, usize) {
    let base = LIVE.load(Relaxed);
    PEAK.store(base, Relaxed);
    let rewards = score(model, images);
    (rewards, PEAK.load(Relaxed) - base)
}

#[test]
fn a_batch_grows_by_its_tokens_alone() {
    let dir = common::committed_model_dir();
    let mut model = adapt2reward::load_model(&dir, &[paths::backbones_dir()], &Device::Cpu)
        .expect("load the default model")
        .model;
    model.prepare_inference(Precision::F32).expect("f32");
    let c = model.config.clone();
    let (t, v) = (c.frames, c.views.len());
    assert_eq!(v, 2, "the default scores at two views");
    let traj = t * v * 3 * c.image_height * c.image_width;
    // 24 and 72 trajectories: 192 and 576 frames, 6 and 18 frame chunks of 32, 2 and 4
    // temporal blocks of 20 trajectories (`TEMPORAL_BLOCK_ROWS`); the small batch is the
    // large one's first 24.
    let (small, large) = (24, 72);
    let images = common::pseudo_random_values(large * traj, 7);
    // Warm: the instruction's text features, oneDNN's primitives, full-size blocks.
    let _ = score(&mut model, &images[..small * traj]);
    let (first, extra_small) = score_counted(&mut model, &images[..small * traj]);
    let (rewards, extra_large) = score_counted(&mut model, &images);

    let frames = (large - small) * t * v;
    let (positions, dim) = (
        c.temporal.positions_per_frame(),
        c.frame_encoder.hidden_size,
    );
    let per_frame = positions * dim * 4;
    let (token_growth, frame_growth) = (frames * per_frame, (large - small) * traj * 4);
    let growth = extra_large.saturating_sub(extra_small);
    eprintln!(
        "peak extra {:.1} MB at {small} trajectories, {:.1} MB at {large}: +{:.1} MB for \
         +{:.1} MB of frame tokens (+{:.1} MB of frames)",
        extra_small as f64 / 1e6,
        extra_large as f64 / 1e6,
        growth as f64 / 1e6,
        token_growth as f64 / 1e6,
        frame_growth as f64 / 1e6,
    );
    // Only the tokens grow with the batch: a copy of its frames (+frame_growth), of its tokens
    // (+token_growth) or the temporal encoder on all trajectories at once breaks it.
    assert!(
        growth < token_growth + token_growth / 4,
        "{frames} frames more made the peak {growth} bytes larger: more than their tokens \
         ({token_growth}) and a quarter"
    );
    // The blocks give each trajectory its own score: as in the smaller batch, and as alone.
    assert_eq!(rewards.len(), large);
    for (j, r) in first.iter().enumerate() {
        assert!(
            (rewards[j] - r).abs() < 1e-5,
            "trajectory {j}: {} and {r}",
            rewards[j]
        );
    }
    for j in [19, 20, 39, 40, 71] {
        let alone = score(&mut model, &images[j * traj..(j + 1) * traj]);
        assert!(
            (alone[0] - rewards[j]).abs() < 1e-5,
            "trajectory {j}: {} in the batch, {} alone",
            rewards[j],
            alone[0]
        );
    }
}
