//! Reads a cache of HM features (from `experiments cache build` or `experiments run`) the way a
//! recogniser of your own would: the meta, then each clip's step features, with the invalid
//! steps skipped. No libtorch needed.
//!
//!     cargo run -p feature_cache --example read_hm_cache -- CACHE_DIR [CLIP_ID]
//!
//! A run's caches live in `.cache/hm/<name>/` (the run's report names the folder).

use feature_cache::hm_cache::HmCache;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let dir = args
        .next()
        .ok_or("usage: read_hm_cache CACHE_DIR [CLIP_ID]")?;
    let cache = HmCache::open(&dir)?;
    let meta = &cache.meta;
    println!(
        "{dir}: {} clips, {} steps of {} channels (schema {}, pooling {:?})",
        cache.len(),
        meta.steps.len(),
        meta.dim,
        meta.schema_version,
        meta.pooling
    );
    let clips = cache.clips();
    let clip = match args.next() {
        Some(id) => id,
        None => clips.first().ok_or("the cache holds no clip")?.to_string(),
    };
    let features = cache.get(&clip)?;
    println!("clip {clip} (video {}):", features.video);
    for (s, name) in meta.steps.iter().enumerate() {
        let row = &features.features[s * meta.dim..(s + 1) * meta.dim];
        if features.valid(s) {
            let norm = row.iter().map(|x| x * x).sum::<f32>().sqrt();
            println!(
                "  {name:>24}  frame {:>7}  |a| = {norm:.4}  a[0..3] = {:?}",
                features.frames[s],
                &row[..row.len().min(3)]
            );
        } else {
            println!(
                "  {name:>24}  frame {:>7}  invalid: {}",
                features.frames[s],
                features.status[s].name()
            );
        }
    }
    Ok(())
}
