//! Cross-fitting (`run --cross-fit K`): the fit part's clips get their HM features from K
//! Uni-Hands, each trained on the fit part without those clips' videos, so the enhanced arm
//! trains on forecasts made for clips the forecaster never saw, as it is evaluated. Selection and
//! validation clips keep the Uni-Hand trained on the whole fit part (unseen by it already).

use crate::data_root::DataRoot;
use crate::splits::Splits;
use crate::unihand_job::{self, Trained};
use hmf::eval::{constant_velocity, mean_ci, per_window_errors, MeanCi};
use hmf::forecast::forecast;
use hmf::model::{UniHand, UniHandConfig};
use rulstm::Segment;
use serde::Serialize;
use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;
use tch::Tensor;

#[derive(Debug, thiserror::Error)]
pub enum CrossFitError {
    #[error("--cross-fit {k}: needs at least 2 folds and at most one per fit video (the fit part has {videos} videos)")]
    Folds { k: usize, videos: usize },
    #[error("building fold {fold}'s windows: {source}")]
    Windows {
        fold: usize,
        source: hmf::windows::WindowError,
    },
    #[error("training fold {fold}'s Uni-Hand: {source}")]
    Train {
        fold: usize,
        source: hmf::train::HmfTrainError,
    },
    #[error("fold {fold}: {message}")]
    Evaluation { fold: usize, message: String },
    #[error(transparent)]
    DataRoot(#[from] crate::data_root::DataRootError),
}

/// The fit part's videos in K folds: the sorted video ids, video i in fold i mod K (the rule of
/// a sharded cache build, so whole videos stay together).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Folds {
    pub k: usize,
    /// Each fold's videos, sorted.
    pub videos: Vec<Vec<String>>,
}

impl Folds {
    pub fn by_video(fit: &[Segment], k: usize) -> Result<Self, CrossFitError> {
        let sorted: BTreeSet<&str> = fit.iter().map(|s| s.video.as_str()).collect();
        if k < 2 || k > sorted.len() {
            return Err(CrossFitError::Folds {
                k,
                videos: sorted.len(),
            });
        }
        let mut videos = vec![Vec::new(); k];
        for (i, v) in sorted.into_iter().enumerate() {
            videos[i % k].push(v.to_string());
        }
        Ok(Folds { k, videos })
    }

    /// Videos outside the fit part (the selection or validation split's) dealt to the folds by
    /// the same rule: sorted ids, video i to fold i mod K.
    pub fn deal(&self, segments: &[Segment]) -> BTreeMap<String, usize> {
        let sorted: BTreeSet<&str> = segments.iter().map(|s| s.video.as_str()).collect();
        sorted
            .into_iter()
            .enumerate()
            .map(|(i, v)| (v.to_string(), i % self.k))
            .collect()
    }

    /// The fold holding `video` (None for a video outside the fit part).
    pub fn fold_of(&self, video: &str) -> Option<usize> {
        self.videos
            .iter()
            .position(|vs| vs.binary_search_by(|v| v.as_str().cmp(video)).is_ok())
    }

    /// Fold `f`'s Uni-Hand training clips (the fit part without fold f's videos) and its
    /// held-out clips (fold f's), each in the fit part's order.
    pub fn split(&self, fit: &[Segment], f: usize) -> (Vec<Segment>, Vec<Segment>) {
        let (held_out, training): (Vec<Segment>, Vec<Segment>) = fit
            .iter()
            .cloned()
            .partition(|s| self.fold_of(&s.video) == Some(f));
        (training, held_out)
    }
}

/// Where the selection and validation clips' HM features come from under cross-fitting.
#[derive(Clone, Copy, PartialEq, Eq, Debug, Default, Serialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum EvalSource {
    /// The full Uni-Hand's, and the fit clips' fold features mapped into its coordinates by a
    /// linear map per fold (least squares on the selection part's clips, no labels). The
    /// default: each Uni-Hand has latent coordinates of its own, which a linear map aligns to
    /// within 12-18 % of the features' energy, and only this source kept the in-sample gain on
    /// both world families (docs/runs.md, "Cross-fitting").
    #[default]
    Aligned,
    /// A fold's Uni-Hand (videos dealt to the folds as the fit part's are): every clip's
    /// features come from one of the same K models the branch trained on.
    Fold,
    /// The Uni-Hand trained on the whole fit part, unaligned: the branch is evaluated on
    /// features of a model it never trained on.
    Full,
}

/// The linear map a W + b taking fold features into the full Uni-Hand's coordinates, fitted by
/// ridge-regularised least squares on the rows valid in both ([N, T, d] each, the same clips).
pub struct Alignment {
    /// [d, d]
    pub weight: Tensor,
    /// [d]
    pub bias: Tensor,
}

impl Alignment {
    pub fn fit(full: &Tensor, fold: &Tensor) -> Alignment {
        use tch::Kind;
        let d = full.size()[2];
        let (y, x) = rows_valid_in_both(full, fold);
        let (mx, my) = (
            x.mean_dim(0, true, Kind::Double),
            y.mean_dim(0, true, Kind::Double),
        );
        let (xc, yc) = (&x - &mx, &y - &my);
        // ridge 1e-3 of the mean variance keeps a rank-deficient fold channel finite
        let gram = xc.transpose(0, 1).matmul(&xc);
        let ridge = 1e-3
            * gram
                .diagonal(0, 0, 1)
                .mean(Kind::Double)
                .double_value(&[])
                .max(1e-12);
        let eye = Tensor::eye(d, (Kind::Double, tch::Device::Cpu));
        let weight =
            Tensor::linalg_solve(&(gram + eye * ridge), &xc.transpose(0, 1).matmul(&yc), true);
        let bias = (my - mx.matmul(&weight)).squeeze_dim(0);
        Alignment {
            weight: weight.to_kind(Kind::Float),
            bias: bias.to_kind(Kind::Float),
        }
    }

    /// The fold features [.., d] in the full Uni-Hand's coordinates; all-zero (invalid) rows
    /// stay zero.
    pub fn apply(&self, fold: &Tensor) -> Tensor {
        let valid = fold
            .abs()
            .sum_dim_intlist(-1, true, tch::Kind::Float)
            .gt(0.0)
            .to_kind(tch::Kind::Float);
        (fold.matmul(&self.weight) + &self.bias) * valid
    }
}

/// One fold's Uni-Hand.
pub struct FoldModel {
    pub fold: usize,
    pub dir: PathBuf,
    pub trained: Trained,
    /// The clips whose HM features it gives (its fold's).
    pub held_out: Vec<Segment>,
    pub training_clips: usize,
    pub seconds: f64,
}

/// Trains (or reuses from `.cache/unihand/`, keyed by its training clips) each fold's Uni-Hand.
/// `progress(fold, step, steps, loss)`.
pub fn train_folds(
    root: &DataRoot,
    splits: &Splits,
    cfg: &UniHandConfig,
    folds: &Folds,
    device: tch::Device,
    precision: common::precision::Precision,
    progress: &mut dyn FnMut(usize, usize, usize, f64),
) -> Result<Vec<FoldModel>, CrossFitError> {
    let mut out = Vec::new();
    for f in 0..folds.k {
        let t0 = std::time::Instant::now();
        let (training, held_out) = folds.split(&splits.fit, f);
        let fold_splits = Splits {
            fit: training,
            ..splits.clone()
        };
        let dir = unihand_job::unihand_dir(root, &fold_splits, cfg, device, precision)?;
        let set = unihand_job::windows(root, &fold_splits.fit, cfg)
            .map_err(|source| CrossFitError::Windows { fold: f, source })?;
        let steps = unihand_job::training_steps(cfg, &set);
        let mut done = 0;
        let trained = common::precision::with_precision(precision, || {
            unihand_job::train(&set, cfg, 0, &dir, true, device, &mut |_, _, l| {
                done += 1;
                progress(f, done, steps, l)
            })
        })
        .map_err(|source| CrossFitError::Train { fold: f, source })?;
        out.push(FoldModel {
            fold: f,
            dir,
            trained,
            held_out,
            training_clips: fold_splits.fit.len(),
            seconds: t0.elapsed().as_secs_f64(),
        });
    }
    Ok(out)
}

/// Uni-Hand's errors on the same fit-part windows, forecast by the Uni-Hand trained on them (in
/// sample) and by their fold's (cross-fitted), with constant velocity as the yardstick.
#[derive(Debug, Clone, Serialize)]
pub struct CrossFitTrajectories {
    pub windows: usize,
    pub in_sample_ade: MeanCi,
    pub in_sample_fde: MeanCi,
    pub cross_fitted_ade: MeanCi,
    pub cross_fitted_fde: MeanCi,
    pub cvh_ade: MeanCi,
}

/// Evaluates both forecasters on about `n` supervised windows of the fit part, spread evenly
/// over each fold's windows.
pub fn trajectories(
    root: &DataRoot,
    full: &UniHand,
    models: &[FoldModel],
    n: usize,
) -> Result<CrossFitTrajectories, CrossFitError> {
    let per_fold = n.div_ceil(models.len().max(1));
    let (mut ins, mut cross, mut cvh) = (Vec::new(), Vec::new(), Vec::new());
    for m in models {
        let set = unihand_job::windows(root, &m.held_out, &full.cfg).map_err(|source| {
            CrossFitError::Windows {
                fold: m.fold,
                source,
            }
        })?;
        let eval = |message: String| CrossFitError::Evaluation {
            fold: m.fold,
            message,
        };
        hmf::forecast::check_width(full, &set).map_err(eval)?;
        let sup = set.supervised();
        let step = (sup.len() / per_fold.max(1)).max(1);
        let idx: Vec<i64> = sup.into_iter().step_by(step).take(per_fold).collect();
        if idx.is_empty() {
            continue;
        }
        let gt = set
            .batch
            .future_waypoints
            .index_select(0, &Tensor::from_slice(&idx));
        let errs = |pred: &Tensor| per_window_errors(pred, &gt);
        ins.push(errs(&forecast(full, &set, &idx, 0).0));
        cross.push(errs(&forecast(&m.trained.model, &set, &idx, 0).0));
        cvh.push(errs(&constant_velocity(
            &set,
            &idx,
            full.cfg.window.n_future,
        )));
    }
    let cat = |v: &[(Vec<f64>, Vec<f64>)], fde: bool| -> MeanCi {
        let all: Vec<f64> = v
            .iter()
            .flat_map(|(a, f)| if fde { f.clone() } else { a.clone() })
            .collect();
        mean_ci(&all)
    };
    Ok(CrossFitTrajectories {
        windows: ins.iter().map(|(a, _)| a.len()).sum(),
        in_sample_ade: cat(&ins, false),
        in_sample_fde: cat(&ins, true),
        cross_fitted_ade: cat(&cross, false),
        cross_fitted_fde: cat(&cross, true),
        cvh_ade: cat(&cvh, false),
    })
}

/// How far a fold's Uni-Hand's HM features lie from the full one's on the same clips: each
/// Uni-Hand learns its own latent coordinates, so cross-fitting trains the branch on features of
/// other models than the ones it is evaluated on.
#[derive(Debug, Clone, Serialize)]
pub struct Agreement {
    pub fold: usize,
    /// Valid (clip, step) rows compared.
    pub rows: usize,
    /// Mean over channels of the Pearson correlation of the two models' features.
    pub correlation: f64,
    /// ||fold - full||^2 / ||full - mean(full)||^2 over the rows (0: the same features).
    pub unexplained: f64,
    /// The same after the fold's linear alignment (fitted on these rows).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub aligned_unexplained: Option<f64>,
}

/// The [rows, d] rows of two [N, T, d] feature tensors of the same clips that are valid (not all
/// zero) in both, in double precision.
fn rows_valid_in_both(a: &Tensor, b: &Tensor) -> (Tensor, Tensor) {
    use tch::Kind;
    let d = a.size()[2];
    let (a, b) = (a.reshape([-1, d]), b.reshape([-1, d]));
    let valid = |t: &Tensor| t.abs().sum_dim_intlist(-1, false, Kind::Float).gt(0.0);
    let keep = valid(&a).logical_and(&valid(&b)).nonzero().squeeze_dim(1);
    (
        a.index_select(0, &keep).to_kind(Kind::Double),
        b.index_select(0, &keep).to_kind(Kind::Double),
    )
}

/// [`Agreement`] of `fold`'s features with `full`'s, both [N, T, d] for the same clips (rows
/// valid in both only: an invalid step is all zeros).
pub fn agreement(fold_index: usize, full: &Tensor, fold: &Tensor) -> Agreement {
    use tch::Kind;
    let (a, b) = rows_valid_in_both(full, fold);
    let rows = a.size()[0] as usize;
    if rows < 2 {
        return Agreement {
            fold: fold_index,
            rows,
            correlation: f64::NAN,
            unexplained: f64::NAN,
            aligned_unexplained: None,
        };
    }
    let (ca, cb) = (
        &a - a.mean_dim(0, true, Kind::Double),
        &b - b.mean_dim(0, true, Kind::Double),
    );
    let cov = (&ca * &cb).sum_dim_intlist(0, false, Kind::Double);
    let norm = |c: &Tensor| c.square().sum_dim_intlist(0, false, Kind::Double).sqrt();
    let corr = cov / (norm(&ca) * norm(&cb)).clamp_min(1e-12);
    Agreement {
        fold: fold_index,
        rows,
        correlation: corr.mean(Kind::Double).double_value(&[]),
        unexplained: ((&b - &a).square().sum(Kind::Double) / ca.square().sum(Kind::Double))
            .double_value(&[]),
        aligned_unexplained: None,
    }
}

/// What a cross-fitted run records (results.json `cross_fit`, the report's section).
#[derive(Debug, Clone, Serialize)]
pub struct CrossFitRecord {
    pub folds: Folds,
    pub eval: EvalSource,
    /// Per fold: its Uni-Hand's folder, training and held-out clip counts, seconds.
    pub models: Vec<serde_json::Value>,
    pub trajectories: CrossFitTrajectories,
    /// The validation windows' Uni-Hand ADE (the run's trajectory table), for the gaps.
    pub validation_ade: f64,
    /// Each fold Uni-Hand's features against the full one's on the selection part.
    pub agreement: Vec<Agreement>,
}

impl CrossFitRecord {
    pub fn new(
        folds: Folds,
        eval: EvalSource,
        models: &[FoldModel],
        trajectories: CrossFitTrajectories,
        validation_ade: f64,
        agreement: Vec<Agreement>,
    ) -> Self {
        CrossFitRecord {
            folds,
            eval,
            models: models
                .iter()
                .map(|m| {
                    serde_json::json!({
                        "fold": m.fold, "unihand": m.dir, "training_clips": m.training_clips,
                        "held_out_clips": m.held_out.len(), "seconds": m.seconds,
                    })
                })
                .collect(),
            trajectories,
            validation_ade,
            agreement,
        }
    }

    pub fn markdown(&self) -> String {
        let t = &self.trajectories;
        let f = |e: &MeanCi| format!("{:.4} [{:.4}, {:.4}]", e.mean, e.lo, e.hi);
        let mut out = format!(
            "The fit part's clips get their HM features from {} Uni-Hands, each trained without those clips' videos (folds by video: sorted ids, video i in fold i mod {}); selection and validation clips {}.\n\n| fold | videos | Uni-Hand training clips | held-out clips |\n|---|---|---|---|\n",
            self.folds.k,
            self.folds.k,
            match self.eval {
                EvalSource::Full => "from the Uni-Hand trained on the whole fit part (`--cross-fit-eval full`)",
                EvalSource::Fold => "from one fold's Uni-Hand each, their videos dealt to the folds by the same rule (`--cross-fit-eval fold`)",
                EvalSource::Aligned => "from the Uni-Hand trained on the whole fit part, and the fit clips' fold features mapped into its coordinates by a linear map per fold fitted on the selection part (`--cross-fit-eval aligned`)",
            }
        );
        for (m, v) in self.models.iter().zip(&self.folds.videos) {
            out.push_str(&format!(
                "| {} | {} | {} | {} |\n",
                m["fold"],
                v.len(),
                m["training_clips"],
                m["held_out_clips"]
            ));
        }
        out.push_str(&format!(
            "\nOn the same {} fit-part windows (ADE / FDE, 95 % CI over windows):\n\n| forecaster | ADE | FDE |\n|---|---|---|\n| Uni-Hand trained on these clips (in sample) | {} | {} |\n| their fold's Uni-Hand (cross-fitted) | {} | {} |\n| constant velocity | {} | |\n\nTraining-minus-validation ADE gap (validation {:.4}): in sample {:+.4}, cross-fitted {:+.4}.\n",
            t.windows,
            f(&t.in_sample_ade),
            f(&t.in_sample_fde),
            f(&t.cross_fitted_ade),
            f(&t.cross_fitted_fde),
            f(&t.cvh_ade),
            self.validation_ade,
            t.in_sample_ade.mean - self.validation_ade,
            t.cross_fitted_ade.mean - self.validation_ade,
        ));
        if !self.agreement.is_empty() {
            out.push_str("\nEach Uni-Hand learns its own latent coordinates, so the branch trains on other models' features than it is evaluated on. Agreement of each fold Uni-Hand's HM features with the full one's on the selection part's clips (unseen by all of them):\n\n| fold | rows | mean channel correlation | unexplained (\\|fold - full\\|² / \\|full - mean\\|²) | unexplained after the linear alignment (fitted on these rows) |\n|---|---|---|---|---|\n");
            for a in &self.agreement {
                out.push_str(&format!(
                    "| {} | {} | {:.3} | {:.3} | {} |\n",
                    a.fold,
                    a.rows,
                    a.correlation,
                    a.unexplained,
                    a.aligned_unexplained
                        .map(|u| format!("{u:.3}"))
                        .unwrap_or_else(|| "not fitted".into())
                ));
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::splits::tests::seg;

    #[test]
    fn agreement_is_perfect_for_the_same_features_and_ignores_invalid_rows() {
        let full = Tensor::from_slice(&[1f32, 2., 3., 5., 0., 0., 4., 1.]).view([2, 2, 2]);
        let same = agreement(0, &full, &full);
        assert_eq!(same.rows, 3);
        assert!((same.correlation - 1.0).abs() < 1e-12 && same.unexplained.abs() < 1e-12);
        // a sign flip: correlation -1, and the distance is 4 x the centred energy plus the mean's
        let flipped = agreement(1, &full, &(-&full));
        assert!((flipped.correlation + 1.0).abs() < 1e-12);
        assert!(flipped.unexplained > 4.0);
        // a row invalid in the fold's features is left out
        let holed = full.copy();
        let _ = holed.get(0).get(0).fill_(0.0);
        assert_eq!(agreement(2, &full, &holed).rows, 2);
    }

    #[test]
    fn the_alignment_recovers_a_linear_map_and_keeps_invalid_rows_zero() {
        tch::manual_seed(3);
        let full = Tensor::randn([40, 3, 4], (tch::Kind::Float, tch::Device::Cpu));
        let w = Tensor::from_slice(&[
            0f32, 2., 0., 0., 1., 0., 0., 0., 0., 0., -1., 0., 0., 0., 0., 3.,
        ])
        .view([4, 4]);
        let b = Tensor::from_slice(&[1f32, -2., 0.5, 0.]);
        // fold = (full - b) w^-1, so fold w + b = full
        let fold = (&full - &b).matmul(&w.inverse());
        let al = Alignment::fit(&full, &fold);
        let mapped = al.apply(&fold);
        // the ridge (1e-3 of the mean channel variance) shrinks the fold's low-variance channel
        // (variance 1/9) by about 1.4 %
        let err = (&mapped - &full).abs().max().double_value(&[]);
        assert!(err < 0.05, "max error {err}");
        let identity = Alignment::fit(&full, &full).apply(&full);
        assert!((&identity - &full).abs().max().double_value(&[]) < 1e-2);
        let zeros = Tensor::zeros([2, 4], (tch::Kind::Float, tch::Device::Cpu));
        assert_eq!(
            al.apply(&zeros)
                .abs()
                .sum(tch::Kind::Float)
                .double_value(&[]),
            0.0
        );
    }

    #[test]
    fn folds_hold_whole_videos_and_each_fold_model_trains_without_its_own() {
        let fit: Vec<Segment> = (0..40)
            .map(|i| seg(i, &format!("P{:02}_0{}", 1 + i % 4, 1 + i % 5)))
            .collect();
        let folds = Folds::by_video(&fit, 3).unwrap();
        let all: BTreeSet<&str> = fit.iter().map(|s| s.video.as_str()).collect();
        assert_eq!(folds.videos.iter().map(Vec::len).sum::<usize>(), all.len());
        let sizes: Vec<usize> = folds.videos.iter().map(Vec::len).collect();
        assert!(sizes.iter().max().unwrap() - sizes.iter().min().unwrap() <= 1);
        for f in 0..3 {
            let (training, held_out) = folds.split(&fit, f);
            assert_eq!(training.len() + held_out.len(), fit.len());
            let seen: BTreeSet<&str> = training.iter().map(|s| s.video.as_str()).collect();
            assert!(held_out
                .iter()
                .all(|s| !seen.contains(s.video.as_str()) && folds.fold_of(&s.video) == Some(f)));
        }
        assert_eq!(folds, Folds::by_video(&fit, 3).unwrap());
        assert_eq!(folds.fold_of("P99_01"), None);
        for k in [0, 1, all.len() + 1] {
            assert!(matches!(
                Folds::by_video(&fit, k),
                Err(CrossFitError::Folds { .. })
            ));
        }
    }
}
