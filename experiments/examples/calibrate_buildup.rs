//! The calibration behind `BUILDUP_CURRENT_SCALE` (docs/synthetic_world.md, `buildup` family):
//! for each candidate end weight of the running action, the `small` world of the `buildup`
//! family (seed 0, hand signal 1) is generated into OUT/scale-<s>/ and the features-only linear
//! probe (`experiments probe --observed`) is scored at every observed fraction. The rule, fixed
//! before the table was seen: the largest candidate whose probe at 100 % observed is at most
//! 85 % top-5, so that recognition stays well below the ceiling while the evidence still grows.
//!
//! cargo run --release -p experiments --example calibrate_buildup -- OUT
use experiments::probe::{run_probe_at, ProbeAt, ProbeInputs};
use experiments::synth::{Family, Preset, World, WorldConfig};

const CANDIDATES: [f64; 5] = [0.25, 0.375, 0.5, 0.75, 1.0];
const CEILING_RULE: f64 = 0.85;

fn main() -> anyhow::Result<()> {
    let out = std::path::PathBuf::from(
        std::env::args()
            .nth(1)
            .unwrap_or_else(|| "runs/calibrate-buildup".into()),
    );
    let mut table = vec![
        "| end weight | 12.5 % | 25 % | 37.5 % | 50 % | 62.5 % | 75 % | 87.5 % | 100 % |"
            .to_string(),
        "|---|---|---|---|---|---|---|---|---|".to_string(),
    ];
    let mut chosen = None;
    for s in CANDIDATES {
        let mut cfg = WorldConfig::family(Preset::Small, Family::Buildup, 0, 1.0);
        cfg.story.current_scale = s;
        let dir = out.join(format!("scale-{s}"));
        experiments::synth::generate(&World::synthetic(cfg)?, &dir, &|_| {})?;
        let root = experiments::data_root::DataRoot::open(&dir)?;
        let mut cells = Vec::new();
        let mut last = 0.0;
        for j in 0..8 {
            let p = run_probe_at(&root, ProbeAt::Observed(j), ProbeInputs::Features, None, 0)?;
            cells.push(format!("{:.2}", 100.0 * p.top5_accuracy));
            last = p.top5_accuracy;
        }
        table.push(format!("| {s} | {} |", cells.join(" | ")));
        eprintln!("{}", table.last().expect("a row"));
        if last <= CEILING_RULE {
            chosen = Some(s);
        }
    }
    let text = format!(
        "Features-only linear probe, top-5 action accuracy (%) on validation, `small` buildup world (seed 0, hand signal 1), per observed fraction.\n\n{}\n\nRule: the largest end weight with the probe at 100 % observed at most {:.0} %: {}.\n",
        table.join("\n"),
        100.0 * CEILING_RULE,
        chosen.map_or("none".to_string(), |s| s.to_string())
    );
    std::fs::create_dir_all(&out)?;
    std::fs::write(out.join("calibration.md"), &text)?;
    println!("{text}");
    Ok(())
}
