//! The frame samplers against the reference's own output (`golden/rulstm/sampler.csv`,
//! `early_recognition.csv`), configurations read from the manifest.

use rulstm::sampler::{early_recognition_frames, sample_frames_past, time_offsets};

#[test]
fn anticipation_sampler_matches_reference_exactly() {
    let manifest = testkit::golden_manifest("rulstm");
    let configs = manifest["sampler.csv"]["configs"]
        .as_array()
        .expect("configs in manifest");
    let mut rdr =
        csv::Reader::from_path(testkit::golden_dir("rulstm").join("sampler.csv")).unwrap();
    let mut checked = vec![0usize; configs.len()];
    let mut valid = vec![0usize; configs.len()];
    for rec in rdr.records() {
        let rec = rec.unwrap();
        let cid: usize = rec[0].parse().unwrap();
        let c = &configs[cid];
        let (alpha, l, fps) = (
            c["alpha"].as_f64().unwrap(),
            c["L"].as_u64().unwrap() as usize,
            c["fps"].as_f64().unwrap(),
        );
        let offsets = time_offsets(alpha, l);
        let stamps: Vec<f64> = c["time_stamps"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        assert_eq!(offsets, stamps, "config {cid} offsets");
        let start: u32 = rec[1].parse().unwrap();
        let got = sample_frames_past(start, &offsets, fps);
        let want_valid = &rec[2] == "1";
        let want: Vec<i64> = (0..l).map(|k| rec[3 + k].parse().unwrap()).collect();
        assert_eq!(got.valid, want_valid, "config {cid} start {start}");
        assert_eq!(got.frames, want, "config {cid} start {start}");
        checked[cid] += 1;
        valid[cid] += got.valid as usize;
    }
    for (cid, c) in configs.iter().enumerate() {
        assert_eq!(checked[cid] as u64, c["n_rows"].as_u64().unwrap());
        assert_eq!(valid[cid] as u64, c["n_valid"].as_u64().unwrap());
    }
}

#[test]
fn early_recognition_frames_match_reference_exactly() {
    let mut rdr =
        csv::Reader::from_path(testkit::golden_dir("rulstm").join("early_recognition.csv"))
            .unwrap();
    let headers = rdr.headers().unwrap().clone();
    let n = headers.iter().filter(|h| h.starts_with('f')).count();
    let mut rows = 0;
    for rec in rdr.records() {
        let rec = rec.unwrap();
        let (s, e): (u32, u32) = (rec[0].parse().unwrap(), rec[1].parse().unwrap());
        let want: Vec<u32> = (0..n).map(|k| rec[2 + k].parse().unwrap()).collect();
        assert_eq!(early_recognition_frames(s, e, n), want, "start {s} end {e}");
        rows += 1;
    }
    assert!(rows > 0);
}
