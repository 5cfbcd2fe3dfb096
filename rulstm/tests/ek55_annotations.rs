//! The real EK55 split CSVs of RU-LSTM (`tests/fixtures/data/ek55/`) parse, agree with the action table,
//! and the reference sampler drops exactly the rows the reference drops.

use rulstm::{anticipation_frames, read_actions, read_many_shot, read_split, SamplerConfig};

#[test]
fn real_ek55_csvs_parse_and_sampler_drops_reference_rows() {
    let d = testkit::fixture_data("ek55");
    let train = read_split(d.join("training.csv")).unwrap();
    let val = read_split(d.join("validation.csv")).unwrap();
    let actions = read_actions(d.join("actions.csv")).unwrap();
    assert_eq!(
        (train.len(), val.len(), actions.num_actions()),
        (23_493, 4_979, 2_513)
    );
    assert_eq!((actions.num_verbs(), actions.num_nouns()), (125, 352));
    rulstm::annotations::check_labels(&d.join("training.csv"), &train, &actions).unwrap();
    rulstm::annotations::check_labels(&d.join("validation.csv"), &val, &actions).unwrap();
    let cfg = SamplerConfig::default();
    let dropped = |s: &[rulstm::Segment]| {
        s.iter()
            .filter(|s| !anticipation_frames(s.start_frame, &cfg).valid)
            .count()
    };
    assert_eq!((dropped(&train), dropped(&val)), (21, 7));
    let test = read_split(d.join("test_seen.csv")).unwrap();
    assert!(test.iter().all(|s| s.labels.is_none()) && !test.is_empty());
    assert!(
        !read_many_shot(d.join("EPIC_many_shot_verbs.csv"), "verb_class")
            .unwrap()
            .is_empty()
    );
    assert!(
        !read_many_shot(d.join("EPIC_many_shot_nouns.csv"), "noun_class")
            .unwrap()
            .is_empty()
    );
}
