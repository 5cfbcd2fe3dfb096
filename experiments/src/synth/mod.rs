//! The built-in synthetic Epic-Kitchens world: writes a data root in the real file formats
//! (RU-LSTM CSVs and LMDB stores, `hands.csv`, `hands_coverage.csv`, `homographies.csv`) from
//! a documented causal story (`docs/synthetic_world.md`).

pub mod config;
pub mod story;

pub use config::{Family, Preset, StoryParams, WorldConfig};

use feature_cache::FeatureStoreWriter;
use rand::distributions::{Distribution, WeightedIndex};
use rand::Rng;
use rayon::prelude::*;
use rulstm::sampler::{early_recognition_frames, sample_frames_past, time_offsets, SamplerConfig};
use std::collections::{BTreeMap, BTreeSet};
use std::io::Write;
use std::path::{Path, PathBuf};
use story::{rng_for, zipf_weights, Modality, Universe, VideoStory, FPS};

#[derive(Debug, thiserror::Error)]
pub enum SynthError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error(transparent)]
    Store(#[from] feature_cache::StoreError),
    #[error(transparent)]
    Annotations(#[from] rulstm::AnnotationError),
    #[error("invalid world configuration: {0}")]
    Config(String),
    #[error("{path}: exists and holds a different world (world.json differs); choose another --out or delete it")]
    Exists { path: PathBuf },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> SynthError + '_ {
    move |source| SynthError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// One labelled segment row of a split.
#[derive(Debug, Clone)]
pub struct SegmentRow {
    pub id: usize,
    pub video: String,
    pub start_frame: u32,
    pub end_frame: u32,
    pub action: usize,
}

/// A generated world in memory, before writing.
pub struct World {
    pub config: WorldConfig,
    pub universe: Universe,
    pub videos: Vec<VideoStory>,
    pub training: Vec<SegmentRow>,
    pub validation: Vec<SegmentRow>,
    /// (name, verb, noun) per action id.
    pub actions: Vec<(String, usize, usize)>,
    /// Many-shot lists copied from real data (ek55) or derived from training counts.
    pub many_shot: Option<(BTreeSet<usize>, BTreeSet<usize>)>,
}

/// What `generate` wrote.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct WorldSummary {
    pub config: WorldConfig,
    pub training_segments: usize,
    pub validation_segments: usize,
    pub videos: usize,
    pub actions: usize,
    pub stored_frames: usize,
    pub hand_rows: usize,
    pub homography_rows: usize,
    pub bytes_on_disk: u64,
    /// How long this generation took; not written to `world.json`, which is part of the data
    /// fingerprint: the same world generated twice must get the same fingerprint.
    #[serde(skip)]
    pub seconds: f64,
}

impl World {
    /// Builds the world of a `tiny` or `small` preset.
    pub fn synthetic(config: WorldConfig) -> Result<Self, SynthError> {
        config.validate().map_err(SynthError::Config)?;
        let c = &config;
        let mut rng = rng_for(c.seed, &[b"actions"]);
        // Distinct (verb, noun) pairs; verbs and nouns themselves long-tailed.
        let (wv, wn) = (
            WeightedIndex::new(zipf_weights(c.verbs, 0.8)).unwrap(),
            WeightedIndex::new(zipf_weights(c.nouns, 0.6)).unwrap(),
        );
        let mut pairs: Vec<(usize, usize)> = Vec::new();
        while pairs.len() < c.actions {
            let p = (wv.sample(&mut rng), wn.sample(&mut rng));
            if !pairs.contains(&p) {
                pairs.push(p);
            }
        }
        let actions: Vec<(String, usize, usize)> = pairs
            .iter()
            .map(|&(v, n)| (format!("verb{v}_noun{n}"), v, n))
            .collect();
        let universe = Universe::new(
            c.seed,
            c.hand_signal,
            c.story.clone(),
            c.kitchens,
            c.verbs,
            c.nouns,
            pairs,
            [c.feat_dim, c.feat_dim, c.obj_dim],
        );
        let freq = WeightedIndex::new(zipf_weights(c.actions, c.story.action_zipf)).unwrap();
        let prm = &c.story;
        let (mut training, mut validation, mut videos) = (Vec::new(), Vec::new(), Vec::new());
        let mut next_id = 0usize;
        for v in 0..c.train_videos + c.val_videos {
            let kitchen = v % c.kitchens;
            let name = format!("P{:02}_{:02}", kitchen + 1, v / c.kitchens + 1);
            let mut vr = rng_for(c.seed, &[b"timeline", name.as_bytes()]);
            let mut t = vr.gen_range(prm.first_start_s[0]..prm.first_start_s[1]);
            let mut rows = Vec::new();
            for _ in 0..c.segments_per_video {
                let dur = vr.gen_range(prm.duration_s[0]..prm.duration_s[1]);
                let (s, e) = ((t * FPS).round() as u32, ((t + dur) * FPS).round() as u32);
                let a = freq.sample(&mut vr);
                rows.push((s, e, a));
                let seg = SegmentRow {
                    id: next_id,
                    video: name.clone(),
                    start_frame: s,
                    end_frame: e,
                    action: a,
                };
                next_id += 1;
                if v < c.train_videos {
                    training.push(seg)
                } else {
                    validation.push(seg)
                }
                t += dur + vr.gen_range(prm.gap_s[0]..prm.gap_s[1]);
            }
            videos.push(VideoStory::new(&universe, &name, kitchen, rows));
        }
        Ok(World {
            config,
            universe,
            videos,
            training,
            validation,
            actions,
            many_shot: None,
        })
    }

    /// Builds the `ek55` world on the real EK55 CSVs in `csv_dir`: real videos, segment timings
    /// and labels; kitchens are the participants (`P01` of `P01_02`).
    pub fn ek55(mut config: WorldConfig, csv_dir: &Path) -> Result<Self, SynthError> {
        config.validate().map_err(SynthError::Config)?;
        let table = rulstm::read_actions(csv_dir.join("actions.csv"))?;
        let train = rulstm::read_split(csv_dir.join("training.csv"))?;
        let val = rulstm::read_split(csv_dir.join("validation.csv"))?;
        let mv = rulstm::read_many_shot(csv_dir.join("EPIC_many_shot_verbs.csv"), "verb_class")?;
        let mn = rulstm::read_many_shot(csv_dir.join("EPIC_many_shot_nouns.csv"), "noun_class")?;
        let to_rows = |segs: &[rulstm::Segment]| -> Vec<SegmentRow> {
            segs.iter()
                .map(|s| SegmentRow {
                    id: s.id.parse().unwrap_or(0),
                    video: s.video.clone(),
                    start_frame: s.start_frame,
                    end_frame: s.end_frame,
                    action: s.labels.map(|l| l.action).unwrap_or(0),
                })
                .collect()
        };
        let (mut training, mut validation) = (to_rows(&train), to_rows(&val));
        if let Some(n) = config.max_videos {
            let keep: BTreeSet<String> = training
                .iter()
                .chain(&validation)
                .map(|s| s.video.clone())
                .collect::<BTreeSet<_>>()
                .into_iter()
                .take(n)
                .collect();
            training.retain(|s| keep.contains(&s.video));
            validation.retain(|s| keep.contains(&s.video));
        }
        let mut kitchens: BTreeMap<String, usize> = BTreeMap::new();
        let mut per_video: BTreeMap<String, Vec<(u32, u32, usize)>> = BTreeMap::new();
        for s in training.iter().chain(&validation) {
            let k = s.video.split('_').next().unwrap_or(&s.video).to_string();
            let n = kitchens.len();
            kitchens.entry(k).or_insert(n);
            per_video.entry(s.video.clone()).or_default().push((
                s.start_frame,
                s.end_frame,
                s.action,
            ));
        }
        config.kitchens = kitchens.len();
        config.verbs = table.num_verbs();
        config.nouns = table.num_nouns();
        config.actions = table.num_actions();
        let pairs: Vec<(usize, usize)> = table.actions.iter().map(|a| (a.verb, a.noun)).collect();
        let c = &config;
        let universe = Universe::new(
            c.seed,
            c.hand_signal,
            c.story.clone(),
            c.kitchens,
            c.verbs,
            c.nouns,
            pairs,
            [c.feat_dim, c.feat_dim, c.obj_dim],
        );
        let videos = per_video
            .into_iter()
            .map(|(name, rows)| {
                let k = kitchens[name.split('_').next().unwrap_or(&name)];
                VideoStory::new(&universe, &name, k, rows)
            })
            .collect();
        let actions = table
            .actions
            .iter()
            .map(|a| (a.name.clone(), a.verb, a.noun))
            .collect();
        Ok(World {
            config,
            universe,
            videos,
            training,
            validation,
            actions,
            many_shot: Some((mv, mn)),
        })
    }
}

/// Frames the samplers read for one segment: the anticipation window extended by
/// `extra_past_steps` (RU-LSTM's float64 formula, padded like the reference) and the 8
/// early-recognition frames. Empty when the reference drops the segment.
pub fn sampler_frames(start: u32, end: u32, extra_past_steps: usize) -> Vec<u32> {
    let sc = SamplerConfig::default();
    let offsets = time_offsets(sc.alpha, sc.seq_len() + extra_past_steps);
    let past = sample_frames_past(start, &offsets, sc.fps);
    if !sample_frames_past(start, &sc.time_stamps(), sc.fps).valid {
        return Vec::new();
    }
    let mut f: Vec<u32> = past
        .frames
        .iter()
        .filter(|&&f| f >= 1)
        .map(|&f| f as u32)
        .collect();
    f.extend(early_recognition_frames(start, end, 8));
    f
}

fn write_text(path: &Path, text: &str) -> Result<(), SynthError> {
    std::fs::write(path, text).map_err(io(path))
}

fn dir_size(p: &Path) -> u64 {
    let mut n = 0;
    if let Ok(rd) = std::fs::read_dir(p) {
        for e in rd.flatten() {
            let m = match e.metadata() {
                Ok(m) => m,
                Err(_) => continue,
            };
            n += if m.is_dir() {
                dir_size(&e.path())
            } else {
                m.len()
            };
        }
    }
    n
}

/// Writes the world into `out` atomically: everything goes to a sibling `.partial` folder that is
/// renamed when complete. When `out` already holds this exact world, nothing is redone.
pub fn generate(
    world: &World,
    out: &Path,
    progress: &dyn Fn(&str),
) -> Result<WorldSummary, SynthError> {
    let t0 = std::time::Instant::now();
    if out.exists() {
        let summary = out.join("world.json");
        if let Ok(text) = std::fs::read_to_string(&summary) {
            if let Ok(s) = serde_json::from_str::<WorldSummary>(&text) {
                if s.config == world.config {
                    progress(&format!(
                        "{}: this world is already there; nothing to do",
                        out.display()
                    ));
                    return Ok(s);
                }
            }
        }
        return Err(SynthError::Exists {
            path: out.to_path_buf(),
        });
    }
    let name = out
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "world".into());
    let tmp = out.with_file_name(format!(".{name}.partial"));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).map_err(io(&tmp))?;
    let c = &world.config;
    let u = &world.universe;
    let prm = &c.story;

    // Annotations in RU-LSTM's format.
    let split = |rows: &[SegmentRow]| -> String {
        rows.iter()
            .map(|s| {
                let (_, v, n) = &world.actions[s.action];
                format!(
                    "{:05}, {}, {:010}, {:010}, {:03}, {:03}, {:04}\n",
                    s.id, s.video, s.start_frame, s.end_frame, v, n, s.action
                )
            })
            .collect()
    };
    write_text(&tmp.join("training.csv"), &split(&world.training))?;
    write_text(&tmp.join("validation.csv"), &split(&world.validation))?;
    let mut actions = String::from("id,action,verb,noun\n");
    for (k, (name, v, n)) in world.actions.iter().enumerate() {
        actions.push_str(&format!("{k},{name},{v},{n}\n"));
    }
    write_text(&tmp.join("actions.csv"), &actions)?;
    let (many_v, many_n) = match &world.many_shot {
        Some(m) => m.clone(),
        None => many_shot_from_counts(&world.training, &world.actions),
    };
    write_text(
        &tmp.join("EPIC_many_shot_verbs.csv"),
        &format!(
            "verb_class,verb\n{}",
            many_v
                .iter()
                .map(|v| format!("{v},verb{v}\n"))
                .collect::<String>()
        ),
    )?;
    write_text(
        &tmp.join("EPIC_many_shot_nouns.csv"),
        &format!(
            "noun_class,noun\n{}",
            many_n
                .iter()
                .map(|n| format!("{n},noun{n}\n"))
                .collect::<String>()
        ),
    )?;

    // Frames: what the samplers read (features) and the tracker grid inside the coverage.
    let segs_of_video: BTreeMap<&str, Vec<&SegmentRow>> = world
        .training
        .iter()
        .chain(&world.validation)
        .fold(BTreeMap::new(), |mut m, s| {
            m.entry(s.video.as_str()).or_insert_with(Vec::new).push(s);
            m
        });
    let step = (FPS / prm.track_fps).round().max(1.0) as u32;
    struct VideoFrames {
        stored: BTreeSet<u32>,
        grid: BTreeSet<u32>,
        coverage: Vec<(u32, u32)>,
    }
    let frames: Vec<VideoFrames> = world
        .videos
        .iter()
        .map(|v| {
            let mut stored = BTreeSet::new();
            let mut ranges: Vec<(u32, u32)> = Vec::new();
            for s in segs_of_video.get(v.name.as_str()).into_iter().flatten() {
                stored.extend(sampler_frames(
                    s.start_frame,
                    s.end_frame,
                    c.extra_past_steps,
                ));
                let a = (s.start_frame as f64 - prm.coverage_before_s * FPS).max(1.0) as u32;
                let b = s.end_frame + (prm.coverage_after_s * FPS) as u32;
                ranges.push((a, b));
            }
            ranges.sort();
            let mut coverage: Vec<(u32, u32)> = Vec::new();
            for (a, b) in ranges {
                match coverage.last_mut() {
                    Some(last) if a <= last.1 + 1 => last.1 = last.1.max(b),
                    _ => coverage.push((a, b)),
                }
            }
            let mut grid: BTreeSet<u32> = stored
                .iter()
                .copied()
                .filter(|f| coverage.iter().any(|r| r.0 <= *f && *f <= r.1))
                .collect();
            for &(a, b) in &coverage {
                grid.extend((a.div_ceil(step) * step..=b).step_by(step as usize));
            }
            VideoFrames {
                stored,
                grid,
                coverage,
            }
        })
        .collect();

    // Feature stores: compute per video in parallel, write from one thread.
    let mut writers = Vec::new();
    for (m, d) in Modality::ALL.iter().zip(u.dims) {
        writers.push(FeatureStoreWriter::create(tmp.join(m.name()), d)?);
    }
    let mut stored_frames = 0usize;
    let chunk = 8usize;
    for (ci, vids) in world.videos.chunks(chunk).enumerate() {
        let fr = &frames[ci * chunk..ci * chunk + vids.len()];
        let computed: Vec<Vec<(u32, Vec<Vec<f32>>)>> = vids
            .par_iter()
            .zip(fr.par_iter())
            .map(|(v, f)| {
                f.stored
                    .iter()
                    .map(|&fr| {
                        (
                            fr,
                            Modality::ALL.iter().map(|m| v.feature(u, *m, fr)).collect(),
                        )
                    })
                    .collect()
            })
            .collect();
        for (v, rows) in vids.iter().zip(computed) {
            for (frame, vecs) in rows {
                for (w, x) in writers.iter_mut().zip(&vecs) {
                    w.put(&v.name, frame, x)?;
                }
                stored_frames += 1;
            }
        }
        progress(&format!(
            "features: {}/{} videos",
            (ci * chunk + vids.len()),
            world.videos.len()
        ));
    }
    for w in writers {
        w.finish()?;
    }

    // Hands, coverage, homographies.
    let hp = tmp.join("hands.csv");
    let mut hands = std::io::BufWriter::new(std::fs::File::create(&hp).map_err(io(&hp))?);
    writeln!(hands, "video_id,frame,side,x,y,score,joint,contact").map_err(io(&hp))?;
    let cp = tmp.join("hands_coverage.csv");
    let mut cov = std::io::BufWriter::new(std::fs::File::create(&cp).map_err(io(&cp))?);
    writeln!(cov, "video_id,start_frame,end_frame").map_err(io(&cp))?;
    let gp = tmp.join("homographies.csv");
    let mut hom = std::io::BufWriter::new(std::fs::File::create(&gp).map_err(io(&gp))?);
    writeln!(
        hom,
        "video_id,frame,ref_frame,h00,h01,h02,h10,h11,h12,h20,h21,h22"
    )
    .map_err(io(&gp))?;
    let (mut hand_rows, mut hom_rows) = (0usize, 0usize);
    let texts: Vec<(String, String, String, usize, usize)> = world
        .videos
        .par_iter()
        .zip(frames.par_iter())
        .map(|(v, f)| {
            let (mut h, mut g, mut cv) = (String::new(), String::new(), String::new());
            let (mut nh, mut ng) = (0, 0);
            for &(a, b) in &f.coverage {
                cv.push_str(&format!("{},{a},{b}\n", v.name));
            }
            let mut prev: Option<u32> = None;
            let all: BTreeSet<u32> = f.grid.union(&f.stored).copied().collect();
            for &fr in &all {
                if f.grid.contains(&fr) {
                    let st = v.state(u, fr as f64 / FPS);
                    for side in 0..2 {
                        if let Some((x, y, score)) = v.detect(u, &st, side, fr) {
                            let name = if side == 0 { "left" } else { "right" };
                            h.push_str(&format!(
                                "{},{fr},{name},{x:.5},{y:.5},{score:.3},center,{}\n",
                                v.name, st.contact[side] as u8
                            ));
                            nh += 1;
                        }
                    }
                }
                if let Some(p) = prev {
                    let m = v.homography(u, fr, p);
                    g.push_str(&format!(
                        "{},{fr},{p},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6}\n",
                        v.name, m[0], m[1], m[2], m[3], m[4], m[5], m[6], m[7], m[8]
                    ));
                    ng += 1;
                }
                prev = Some(fr);
            }
            (h, g, cv, nh, ng)
        })
        .collect();
    for (h, g, cv, nh, ng) in texts {
        hands.write_all(h.as_bytes()).map_err(io(&hp))?;
        hom.write_all(g.as_bytes()).map_err(io(&gp))?;
        cov.write_all(cv.as_bytes()).map_err(io(&cp))?;
        hand_rows += nh;
        hom_rows += ng;
    }
    for (w, p) in [(hands, &hp), (hom, &gp), (cov, &cp)] {
        w.into_inner()
            .map_err(|e| SynthError::Io {
                path: p.clone(),
                source: e.into_error(),
            })?
            .sync_all()
            .map_err(io(p))?;
    }

    let summary = WorldSummary {
        config: world.config.clone(),
        training_segments: world.training.len(),
        validation_segments: world.validation.len(),
        videos: world.videos.len(),
        actions: world.actions.len(),
        stored_frames,
        hand_rows,
        homography_rows: hom_rows,
        bytes_on_disk: dir_size(&tmp),
        seconds: t0.elapsed().as_secs_f64(),
    };
    write_text(
        &tmp.join("world.json"),
        &serde_json::to_string_pretty(&summary).expect("summary serialises"),
    )?;
    std::fs::rename(&tmp, out).map_err(io(out))?;
    Ok(summary)
}

/// Many-shot classes of a synthetic world: EK55's rule (more than 100 training instances),
/// with the threshold scaled to the size of the training split (EK55: 23,493 segments).
pub fn many_shot_from_counts(
    training: &[SegmentRow],
    actions: &[(String, usize, usize)],
) -> (BTreeSet<usize>, BTreeSet<usize>) {
    let thr = 100.0 * training.len() as f64 / 23_493.0;
    let (mut cv, mut cn) = (
        BTreeMap::<usize, usize>::new(),
        BTreeMap::<usize, usize>::new(),
    );
    for s in training {
        let (_, v, n) = &actions[s.action];
        *cv.entry(*v).or_default() += 1;
        *cn.entry(*n).or_default() += 1;
    }
    let pick = |m: BTreeMap<usize, usize>| {
        m.into_iter()
            .filter(|(_, c)| *c as f64 > thr)
            .map(|(k, _)| k)
            .collect()
    };
    (pick(cv), pick(cn))
}
