//! The Adapt2Reward losses on L2-normalised features, as `docs/method.md` states them:
//! CDC (supervised contrastive over video features, anchors from both domains), VLC (symmetric
//! video↔text InfoNCE with the task's failure texts as extra negatives in the video→text
//! direction), fVLC (a failed video against {its task's text, its task's failure texts}, target
//! its cluster), BCE (the ablation), and a ranking loss within a planner's candidate sets (not
//! the paper's: RankNet's pairwise logistic loss, successes above failures of the same set).
//! Each is the mean over its anchors; the paper prints sums of ratios, the loss is the negative
//! log. Same-task samples other than the pair itself are left out of denominators (they are not
//! negatives), as in supervised contrastive learning.
use std::fmt;
use std::str::FromStr;

use candle_core::{DType, Device, Result, Tensor, D};
use serde::{Deserialize, Serialize};

/// Large negative added to masked logits.
const MASKED: f32 = -1e9;

fn mask_tensor(
    rows: usize,
    cols: usize,
    keep: impl Fn(usize, usize) -> bool,
    dev: &Device,
) -> Result<Tensor> {
    let v: Vec<f32> = (0..rows * cols)
        .map(|i| {
            if keep(i / cols, i % cols) {
                0.0
            } else {
                MASKED
            }
        })
        .collect();
    Tensor::from_vec(v, (rows, cols), dev)
}

/// -log softmax(logits)[target] per row, averaged over the rows listed in `rows`.
fn masked_nll(logits: &Tensor, targets: &[u32]) -> Result<Tensor> {
    let logp = candle_nn::ops::log_softmax(logits, D::Minus1)?;
    let idx = Tensor::new(targets, logits.device())?.unsqueeze(1)?;
    let picked = logp.gather(&idx, 1)?.squeeze(1)?;
    picked.mean_all()?.neg()
}

/// Cross-domain contrastive loss over video features `v` [B, D] with task labels `labels`
/// (human and successful robot samples together). For anchor i, positives are the other
/// samples with the same label; the denominator runs over all j ≠ i. Anchors without a
/// positive are skipped; zero when none has one.
pub fn cdc_loss(v: &Tensor, labels: &[u32], tau: &Tensor) -> Result<Tensor> {
    let b = labels.len();
    let dev = v.device();
    let sims = v.matmul(&v.t()?)?.broadcast_div(tau)?;
    let not_self = mask_tensor(b, b, |i, j| i != j, dev)?;
    let logp = candle_nn::ops::log_softmax(&(sims + not_self)?, D::Minus1)?;
    let mut weights = vec![0f32; b * b];
    let mut anchors = 0usize;
    for i in 0..b {
        let pos: Vec<usize> = (0..b)
            .filter(|&j| j != i && labels[j] == labels[i])
            .collect();
        if pos.is_empty() {
            continue;
        }
        anchors += 1;
        for j in &pos {
            weights[i * b + j] = 1.0 / pos.len() as f32;
        }
    }
    if anchors == 0 {
        return Tensor::zeros((), DType::F32, dev);
    }
    let w = Tensor::from_vec(weights, (b, b), dev)?;
    ((logp * w)?.sum_all()? / anchors as f64)?.neg()
}

/// Video–language contrastive loss. `v` [B, D] videos, `labels` [B] their task indices into
/// `texts` [U, D] (one feature per distinct task text), `failure_texts[u]` the [K, D] failure
/// texts of task u where it has a pool (extra negatives, video→text only).
pub fn vlc_loss(
    v: &Tensor,
    labels: &[u32],
    texts: &Tensor,
    failure_texts: &[Option<Tensor>],
    tau: &Tensor,
) -> Result<Tensor> {
    let b = labels.len();
    let dev = v.device();
    // video → text: over the distinct texts, plus the sample's own failure texts.
    let mut v2t = Vec::with_capacity(b);
    for (i, &l) in labels.iter().enumerate() {
        let vi = v.get(i)?.unsqueeze(0)?;
        let mut logits = vi.matmul(&texts.t()?)?;
        if let Some(Some(f)) = failure_texts.get(l as usize) {
            logits = Tensor::cat(&[&logits, &vi.matmul(&f.t()?)?], 1)?;
        }
        let logits = logits.broadcast_div(tau)?;
        v2t.push(masked_nll(&logits, &[l])?);
    }
    let v2t = (Tensor::stack(&v2t, 0)?.sum_all()? / b as f64)?;
    // text → video: the sample's text against the batch's videos, other same-task videos masked.
    let t_rows = texts.index_select(&Tensor::new(labels, dev)?, 0)?;
    let sims = t_rows.matmul(&v.t()?)?.broadcast_div(tau)?;
    let mask = mask_tensor(b, b, |i, j| i == j || labels[i] != labels[j], dev)?;
    let targets: Vec<u32> = (0..b as u32).collect();
    let t2v = masked_nll(&(sims + mask)?, &targets)?;
    v2t + t2v
}

/// Failure video–language contrastive loss: failed videos `v` [F, D] with their task's text
/// `task_text` [F, D] (row per video), their task's failure texts `failure_texts` [F, K, D],
/// and cluster indices `clusters` [F]: softmax over {t, t^f_1..t^f_K}, target 1 + k*.
pub fn fvlc_loss(
    v: &Tensor,
    task_text: &Tensor,
    failure_texts: &Tensor,
    clusters: &[u32],
    tau: &Tensor,
) -> Result<Tensor> {
    let own = (v * task_text)?.sum_keepdim(1)?; // [F, 1]
    let fails = failure_texts.matmul(&v.unsqueeze(2)?)?.squeeze(2)?; // [F, K]
    let logits = Tensor::cat(&[&own, &fails], 1)?.broadcast_div(tau)?;
    let targets: Vec<u32> = clusters.iter().map(|k| k + 1).collect();
    masked_nll(&logits, &targets)
}

/// Binary cross-entropy of sigmoid(v·t) against the success label (the ablation).
pub fn bce_loss(v: &Tensor, t: &Tensor, success: &[bool]) -> Result<Tensor> {
    let logits = (v * t)?.sum(1)?;
    let y: Vec<f32> = success.iter().map(|&s| if s { 1.0 } else { 0.0 }).collect();
    let y = Tensor::from_vec(y, success.len(), v.device())?;
    candle_nn::loss::binary_cross_entropy_with_logit(&logits, &y)
}

/// softplus(x) = log(1 + eˣ), computed as max(x, 0) + log(1 + e^−|x|) so that it neither
/// overflows nor loses the small values.
fn softplus(x: &Tensor) -> Result<Tensor> {
    x.relu()? + (x.abs()?.neg()?.exp()? + 1.0)?.log()?
}

/// Which scores the ranking loss orders within a candidate set.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RankingScores {
    /// The similarity and, where the task has failure prompts, the log success probability,
    /// the two losses averaged (what the committed default was fine-tuned with).
    #[default]
    Both,
    /// The similarity v·t alone.
    Similarity,
    /// The log success probability alone, where the task has failure prompts (the similarity
    /// for a task without them): the score a model with the success-probability reward rule
    /// serves.
    SuccessProbability,
}

impl RankingScores {
    /// Every choice, in declaration order.
    pub const ALL: [RankingScores; 3] = [
        RankingScores::Both,
        RankingScores::Similarity,
        RankingScores::SuccessProbability,
    ];

    /// The command-line name (`both`, `similarity`, `success-probability`).
    pub fn name(self) -> &'static str {
        match self {
            RankingScores::Both => "both",
            RankingScores::Similarity => "similarity",
            RankingScores::SuccessProbability => "success-probability",
        }
    }
}

impl fmt::Display for RankingScores {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for RankingScores {
    type Err = String;

    /// Parses the command-line name; the config's snake_case spelling is accepted too.
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        let k = s.replace('_', "-");
        RankingScores::ALL
            .into_iter()
            .find(|r| r.name() == k)
            .ok_or_else(|| {
                format!("ranking scores {s:?}: expected both, similarity or success-probability")
            })
    }
}

/// Ranking within one candidate set (a planner's candidates from one scene and start state):
/// RankNet's pairwise logistic loss over every (success, failure) pair of the set, mean over
/// pairs of softplus(score(failure) − score(success)), on the scores `which` names: the
/// reward v·t in units of τ, and/or, where the task has failure prompts `failures` [K, D], the
/// log success probability log softmax([v·t, v·f₁ … v·f_K] / τ)₀ (both: the two averaged).
/// `successes` [S, D] and `failures_v` [F, D] are the set's L2-normalised video features, `t`
/// [1, D] the task's text. A planner executes the best-scored candidate of its set, so what it
/// needs is every success of a set above every failure of the same set, which the contrastive
/// losses, comparing videos of different scenes, never ask for.
pub fn set_ranking_loss(
    successes: &Tensor,
    failures_v: &Tensor,
    t: &Tensor,
    failures: Option<&Tensor>,
    tau: &Tensor,
    which: RankingScores,
) -> Result<Tensor> {
    // The similarity alone needs no success probabilities.
    let failures = failures.filter(|_| which != RankingScores::Similarity);
    let scores = |v: &Tensor| -> Result<(Tensor, Option<Tensor>)> {
        let r = v.matmul(&t.t()?)?.broadcast_div(tau)?; // [N, 1]
        let logp = match failures {
            Some(f) => {
                let all = Tensor::cat(&[&r, &v.matmul(&f.t()?)?.broadcast_div(tau)?], 1)?;
                Some(candle_nn::ops::log_softmax(&all, D::Minus1)?.narrow(1, 0, 1)?)
            }
            None => None,
        };
        Ok((r, logp))
    };
    let (rs, ps) = scores(successes)?;
    let (rf, pf) = scores(failures_v)?;
    // [F, S]: score(failure f) − score(success s).
    let pair = |f: &Tensor, s: &Tensor| -> Result<Tensor> {
        softplus(&f.broadcast_sub(&s.t()?)?)?.mean_all()
    };
    match (which, ps, pf) {
        (RankingScores::Both, Some(ps), Some(pf)) => (pair(&rf, &rs)? + pair(&pf, &ps)?)? * 0.5,
        (RankingScores::SuccessProbability, Some(ps), Some(pf)) => pair(&pf, &ps),
        _ => pair(&rf, &rs),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t2(rows: &[[f32; 2]]) -> Tensor {
        let flat: Vec<f32> = rows.iter().flatten().copied().collect();
        Tensor::from_vec(flat, (rows.len(), 2), &Device::Cpu).expect("tensor")
    }

    fn scalar(t: &Tensor) -> f64 {
        t.to_scalar::<f32>().expect("scalar") as f64
    }

    fn tau(v: f32) -> Tensor {
        Tensor::new(v, &Device::Cpu).expect("tau")
    }

    // Unit vectors at angles, so that dot products are cosines of angle differences.
    fn at(deg: f64) -> [f32; 2] {
        let r = deg.to_radians();
        [r.cos() as f32, r.sin() as f32]
    }

    fn cos(a: f64, b: f64) -> f64 {
        (a - b).to_radians().cos()
    }

    #[test]
    fn cdc_by_hand() {
        // Three videos at 0°, 10°, 90°; labels a, a, b; τ = 0.5.
        let v = t2(&[at(0.0), at(10.0), at(90.0)]);
        let got = scalar(&cdc_loss(&v, &[0, 0, 1], &tau(0.5)).expect("cdc"));
        let e = |x: f64| (x / 0.5).exp();
        // anchor 0: positive 1, denominator {1, 2}; anchor 1: positive 0, denominator {0, 2};
        // anchor 2 has no positive.
        let l0 = -(e(cos(0.0, 10.0)) / (e(cos(0.0, 10.0)) + e(cos(0.0, 90.0)))).ln();
        let l1 = -(e(cos(10.0, 0.0)) / (e(cos(10.0, 0.0)) + e(cos(10.0, 90.0)))).ln();
        let want = (l0 + l1) / 2.0;
        assert!((got - want).abs() < 1e-5, "{got} vs {want}");
    }

    #[test]
    fn vlc_by_hand_with_failure_negatives() {
        // Videos at 0°, 80°; their tasks' texts at 5°, 85°; task 0 has failure texts at 30°, 60°.
        let v = t2(&[at(0.0), at(80.0)]);
        let texts = t2(&[at(5.0), at(85.0)]);
        let fails = vec![Some(t2(&[at(30.0), at(60.0)])), None];
        let got = scalar(&vlc_loss(&v, &[0, 1], &texts, &fails, &tau(0.2)).expect("vlc"));
        let e = |x: f64| (x / 0.2).exp();
        let v2t0 = -(e(cos(0.0, 5.0))
            / (e(cos(0.0, 5.0)) + e(cos(0.0, 85.0)) + e(cos(0.0, 30.0)) + e(cos(0.0, 60.0))))
        .ln();
        let v2t1 = -(e(cos(80.0, 85.0)) / (e(cos(80.0, 5.0)) + e(cos(80.0, 85.0)))).ln();
        let t2v0 = -(e(cos(5.0, 0.0)) / (e(cos(5.0, 0.0)) + e(cos(5.0, 80.0)))).ln();
        let t2v1 = -(e(cos(85.0, 80.0)) / (e(cos(85.0, 0.0)) + e(cos(85.0, 80.0)))).ln();
        let want = (v2t0 + v2t1) / 2.0 + (t2v0 + t2v1) / 2.0;
        assert!((got - want).abs() < 1e-4, "{got} vs {want}");
    }

    #[test]
    fn vlc_masks_same_task_videos_in_text_to_video() {
        // Two videos of the same task: neither is the other's negative.
        let v = t2(&[at(0.0), at(20.0)]);
        let texts = t2(&[at(10.0)]);
        let got = scalar(&vlc_loss(&v, &[0, 0], &texts, &[None], &tau(0.1)).expect("vlc"));
        // v→t: one text only → 0; t→v: each row has only its own video → 0.
        assert!(got.abs() < 1e-6, "{got}");
    }

    #[test]
    fn fvlc_by_hand() {
        // A failed video at 50°, its task text at 0°, failure texts at 45°, 90°, 180°; cluster 0.
        let v = t2(&[at(50.0)]);
        let t = t2(&[at(0.0)]);
        let f = Tensor::from_vec(
            [at(45.0), at(90.0), at(180.0)]
                .iter()
                .flatten()
                .copied()
                .collect::<Vec<f32>>(),
            (1, 3, 2),
            &Device::Cpu,
        )
        .expect("f");
        let got = scalar(&fvlc_loss(&v, &t, &f, &[0], &tau(0.5)).expect("fvlc"));
        let e = |x: f64| (x / 0.5).exp();
        let den = e(cos(50.0, 0.0)) + e(cos(50.0, 45.0)) + e(cos(50.0, 90.0)) + e(cos(50.0, 180.0));
        let want = -(e(cos(50.0, 45.0)) / den).ln();
        assert!((got - want).abs() < 1e-5, "{got} vs {want}");
    }

    #[test]
    fn bce_by_hand() {
        let v = t2(&[at(0.0), at(0.0)]);
        let t = t2(&[at(60.0), at(120.0)]);
        let got = scalar(&bce_loss(&v, &t, &[true, false]).expect("bce"));
        let s = |x: f64| 1.0 / (1.0 + (-x).exp());
        let want = -((s(0.5)).ln() + (1.0 - s(-0.5)).ln()) / 2.0;
        assert!((got - want).abs() < 1e-5, "{got} vs {want}");
    }

    #[test]
    fn set_ranking_by_hand() {
        // Two successes, one failure, the text at 0°: pairs (f, s) at cosines cos 50° − cos 10°
        // and cos 50° − cos 80°, in units of τ.
        let s = t2(&[at(10.0), at(80.0)]);
        let f = t2(&[at(50.0)]);
        let t = t2(&[at(0.0)]);
        let sp = |x: f64| (1.0 + x.exp()).ln();
        let tau_v = 0.2;
        let got = scalar(
            &set_ranking_loss(&s, &f, &t, None, &tau(tau_v as f32), RankingScores::Both)
                .expect("rank"),
        );
        let want = (sp((cos(50.0, 0.0) - cos(10.0, 0.0)) / tau_v)
            + sp((cos(50.0, 0.0) - cos(80.0, 0.0)) / tau_v))
            / 2.0;
        assert!((got - want).abs() < 1e-5, "{got} vs {want}");

        // With failure prompts the log success probabilities are ranked too, and averaged.
        let prompts = t2(&[at(45.0)]);
        let logp = |a: f64| {
            let (r, q) = (cos(a, 0.0) / tau_v, cos(a, 45.0) / tau_v);
            r - (r.exp() + q.exp()).ln()
        };
        let got = scalar(
            &set_ranking_loss(
                &s,
                &f,
                &t,
                Some(&prompts),
                &tau(tau_v as f32),
                RankingScores::Both,
            )
            .expect("rank"),
        );
        let on_p = (sp(logp(50.0) - logp(10.0)) + sp(logp(50.0) - logp(80.0))) / 2.0;
        let want2 = (want + on_p) / 2.0;
        assert!((got - want2).abs() < 1e-5, "{got} vs {want2}");
        // Each score alone; without prompts the success probability falls back to v·t.
        let one = |which, prompts: Option<&Tensor>| {
            scalar(&set_ranking_loss(&s, &f, &t, prompts, &tau(tau_v as f32), which).expect("rank"))
        };
        let sim = one(RankingScores::Similarity, Some(&prompts));
        let prob = one(RankingScores::SuccessProbability, Some(&prompts));
        assert!((sim - want).abs() < 1e-5, "{sim} vs {want}");
        assert!((prob - on_p).abs() < 1e-5, "{prob} vs {on_p}");
        assert!(
            (on_p - want).abs() > 1e-3,
            "the two scores rank differently here"
        );
        let fallback = one(RankingScores::SuccessProbability, None);
        assert!((fallback - want).abs() < 1e-5, "{fallback} vs {want}");
        for r in RankingScores::ALL {
            assert_eq!(r.name().parse::<RankingScores>(), Ok(r));
        }
        assert!("probability".parse::<RankingScores>().is_err());

        // A set ranked right by a wide margin costs almost nothing, one ranked wrong a lot;
        // softplus stays finite far out.
        let right = scalar(
            &set_ranking_loss(
                &t2(&[at(0.0)]),
                &t2(&[at(180.0)]),
                &t,
                None,
                &tau(0.01),
                RankingScores::Both,
            )
            .expect("right"),
        );
        let wrong = scalar(
            &set_ranking_loss(
                &t2(&[at(180.0)]),
                &t2(&[at(0.0)]),
                &t,
                None,
                &tau(0.01),
                RankingScores::Both,
            )
            .expect("wrong"),
        );
        assert!(right < 1e-6, "{right}");
        assert!((wrong - 200.0).abs() < 1e-3, "{wrong}");
    }

    #[test]
    fn set_ranking_gradient_pushes_successes_up() {
        use candle_core::Var;
        let s = Var::from_tensor(&t2(&[at(60.0)])).expect("s");
        let f = Var::from_tensor(&t2(&[at(20.0)])).expect("f");
        let t = t2(&[at(0.0)]);
        let loss = set_ranking_loss(
            s.as_tensor(),
            f.as_tensor(),
            &t,
            None,
            &tau(0.1),
            RankingScores::Both,
        )
        .expect("rank");
        let grads = loss.backward().expect("backward");
        // d loss / d (s · t) < 0 and d loss / d (f · t) > 0: along t (the x axis).
        let gs: Vec<Vec<f32>> = grads.get(s.as_tensor()).expect("gs").to_vec2().expect("v");
        let gf: Vec<Vec<f32>> = grads.get(f.as_tensor()).expect("gf").to_vec2().expect("v");
        assert!(gs[0][0] < 0.0 && gf[0][0] > 0.0, "{gs:?} {gf:?}");
    }

    #[test]
    fn gradients_reach_features_prompts_and_temperature() {
        use candle_core::Var;
        let v = Var::from_tensor(&t2(&[at(0.0), at(30.0), at(70.0)])).expect("v");
        let texts = Var::from_tensor(&t2(&[at(5.0), at(75.0)])).expect("t");
        let fails = Var::from_tensor(&t2(&[at(40.0), at(100.0)])).expect("f");
        let tau = Var::from_tensor(&tau(0.3)).expect("tau");
        let labels = [0u32, 0, 1];
        let f_pool = vec![Some(fails.as_tensor().clone()), None];
        let loss = (cdc_loss(v.as_tensor(), &labels, tau.as_tensor()).expect("cdc")
            + vlc_loss(
                v.as_tensor(),
                &labels,
                texts.as_tensor(),
                &f_pool,
                tau.as_tensor(),
            )
            .expect("vlc"))
        .expect("sum");
        let f3 = fails.as_tensor().unsqueeze(0).expect("f3");
        let fv = fvlc_loss(
            &v.as_tensor().narrow(0, 2, 1).expect("v2"),
            &texts.as_tensor().narrow(0, 0, 1).expect("t0"),
            &f3,
            &[1],
            tau.as_tensor(),
        )
        .expect("fvlc");
        let grads = (loss + fv).expect("total").backward().expect("backward");
        for (name, var) in [
            ("v", &v),
            ("texts", &texts),
            ("failure prompts", &fails),
            ("tau", &tau),
        ] {
            let g = grads
                .get(var.as_tensor())
                .unwrap_or_else(|| panic!("no gradient for {name}"));
            let n = g
                .sqr()
                .and_then(|s| s.sum_all())
                .and_then(|s| s.to_scalar::<f32>())
                .expect("norm");
            assert!(n > 0.0, "zero gradient for {name}");
        }
    }
}
