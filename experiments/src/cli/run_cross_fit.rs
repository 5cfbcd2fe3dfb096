//! `run --cross-fit K`: the fold Uni-Hands, their caches and what the report records
//! (`experiments::cross_fit` holds the folds and the measures).

use super::run::{cache_of_clips, progress_bar};
use anyhow::Result;
use experiments::cross_fit::{self, EvalSource};
use experiments::data_root::DataRoot;
use experiments::fusion::added_features;
use experiments::splits::Splits;
use experiments::unihand_job::RunUniHand;
use feature_cache::hm_cache::HmCache;
use rulstm::dataset::{SequenceSet, Task};
use rulstm::Segment;
use std::collections::BTreeMap;

/// The fold Uni-Hands of a cross-fitted run, their caches of the default pooling, and what the
/// report records.
pub(super) struct CrossFit {
    /// Every video's fold: the fit part's, and the selection and validation videos dealt.
    pub(super) fold_of: BTreeMap<String, usize>,
    pub(super) eval: EvalSource,
    /// Each fold's cached clips (its held-out ones, the selection part, dealt validation clips).
    pub(super) clips: Vec<Vec<Segment>>,
    pub(super) models: Vec<cross_fit::FoldModel>,
    pub(super) caches: Vec<HmCache>,
    pub(super) record: cross_fit::CrossFitRecord,
}

/// `--cross-fit K`: each fold's Uni-Hand (trained on the fit part without the fold's videos, or
/// reused), the caches of its clips, and the in-sample vs cross-fitted trajectories.
pub(super) fn cross_fit_stage(
    root: &DataRoot,
    splits: &Splits,
    unihand: &RunUniHand,
    (k, eval): (usize, EvalSource),
    task: Task,
    (full, selection): (&HmCache, &SequenceSet),
) -> Result<CrossFit> {
    let t0 = std::time::Instant::now();
    let folds = cross_fit::Folds::by_video(&splits.fit, k)?;
    let mut fold_of = folds.deal(&splits.fit);
    let dealt_validation = folds.deal(&splits.validation);
    fold_of.extend(folds.deal(&splits.selection));
    fold_of.extend(dealt_validation.clone());
    let bar = progress_bar("Uni-Hand fold {prefix} [{bar:30}] {pos}/{len} steps, eta {eta}");
    // the fold Uni-Hands train where the full one did
    let device = unihand.trained.model.device();
    let models = cross_fit::train_folds(
        root,
        splits,
        &unihand.cfg,
        &folds,
        device,
        unihand.precision,
        &mut |f, s, n, _| {
            bar.set_prefix(format!("{}/{k}", f + 1));
            bar.set_length(n as u64);
            bar.set_position(s as u64);
        },
    )?;
    bar.finish_and_clear();
    let (caches, agreement, cached) = fold_caches(
        root,
        splits,
        &models,
        (eval, &dealt_validation),
        task,
        (full, selection),
        unihand.precision,
    )?;
    let trajectories = common::precision::with_precision(unihand.precision, || {
        cross_fit::trajectories(root, &unihand.trained.model, &models, 1500)
    })?;
    let record = cross_fit::CrossFitRecord::new(
        folds,
        eval,
        &models,
        trajectories,
        unihand.trajectories.validation.unihand.ade.mean,
        agreement,
    );
    eprintln!(
        "cross-fitting: {k} fold Uni-Hands; fit-window ADE in sample {:.4}, cross-fitted {:.4} (validation {:.4}); fold vs full features on the selection part: correlation {}; {:.1} s",
        record.trajectories.in_sample_ade.mean,
        record.trajectories.cross_fitted_ade.mean,
        record.validation_ade,
        record
            .agreement
            .iter()
            .map(|a| format!("{:.3}", a.correlation))
            .collect::<Vec<_>>()
            .join(", "),
        t0.elapsed().as_secs_f64()
    );
    Ok(CrossFit {
        fold_of,
        eval,
        clips: cached,
        models,
        caches,
        record,
    })
}

/// Each fold Uni-Hand's cache of its held-out clips, the selection part's (to compare the models
/// on) and with `--cross-fit-eval fold` the validation clips dealt to it; with each fold's
/// agreement with the full Uni-Hand on the selection part and the clips cached.
#[allow(clippy::type_complexity)]
fn fold_caches(
    root: &DataRoot,
    splits: &Splits,
    models: &[cross_fit::FoldModel],
    (eval, dealt_validation): (EvalSource, &BTreeMap<String, usize>),
    task: Task,
    (full, selection): (&HmCache, &SequenceSet),
    precision: common::precision::Precision,
) -> Result<(Vec<HmCache>, Vec<cross_fit::Agreement>, Vec<Vec<Segment>>)> {
    let (mut caches, mut agreement, mut cached) = (Vec::new(), Vec::new(), Vec::new());
    let reference = added_features(full, selection, task)?;
    for m in models {
        let dealt = splits.validation.iter().filter(|s| {
            eval == EvalSource::Fold && dealt_validation.get(&s.video) == Some(&m.fold)
        });
        let clips: Vec<Segment> = m
            .held_out
            .iter()
            .chain(&splits.selection)
            .chain(dealt)
            .cloned()
            .collect();
        let cache = cache_of_clips(
            root,
            (&m.trained.model, m.dir.as_path(), precision),
            task,
            Default::default(),
            Some(&clips),
        )?;
        let own = added_features(&cache, selection, task)?;
        let aligned = cross_fit::Alignment::fit(&reference, &own).apply(&own);
        agreement.push(cross_fit::Agreement {
            aligned_unexplained: Some(
                cross_fit::agreement(m.fold, &reference, &aligned).unexplained,
            ),
            ..cross_fit::agreement(m.fold, &reference, &own)
        });
        caches.push(cache);
        cached.push(clips);
    }
    Ok((caches, agreement, cached))
}
