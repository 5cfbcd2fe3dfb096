//! Every metric against the reference's `get_scores` + `validate` output (`golden/rulstm/metrics.*`).

use rulstm::metrics::{evaluate, marginal_indexes, mean_topk_recall, StepScores};
use rulstm::{read_actions, read_many_shot, ManyShot};
use std::collections::HashMap;
use tch::Tensor;

#[test]
fn metrics_match_reference_exactly() {
    let dir = testkit::golden_dir("rulstm");
    let g: HashMap<String, Tensor> = Tensor::read_npz(dir.join("metrics.npz"))
        .unwrap()
        .into_iter()
        .collect();
    let j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("metrics.json")).unwrap()).unwrap();
    let table = read_actions(dir.join("actions.csv")).unwrap();
    let many = ManyShot::from_lists(
        read_many_shot(dir.join("EPIC_many_shot_verbs.csv"), "verb_class").unwrap(),
        read_many_shot(dir.join("EPIC_many_shot_nouns.csv"), "noun_class").unwrap(),
        &table,
    );
    let ints = |t: &Tensor| {
        Vec::<i64>::try_from(t.flatten(0, -1))
            .unwrap()
            .into_iter()
            .map(|v| v as usize)
            .collect::<Vec<_>>()
    };
    assert_eq!(
        many.verbs.iter().copied().collect::<Vec<_>>(),
        ints(&g["many_shot_verbs"])
    );
    assert_eq!(
        many.nouns.iter().copied().collect::<Vec<_>>(),
        ints(&g["many_shot_nouns"])
    );
    assert_eq!(
        many.actions.iter().copied().collect::<Vec<_>>(),
        ints(&g["many_shot_actions"])
    );
    for (verb, name) in [(true, "verb"), (false, "noun")] {
        let idx = marginal_indexes(&table, verb);
        let (ptr, acts) = (
            ints(&g[&format!("{name}_marginal_ptr")]),
            ints(&g[&format!("{name}_marginal_actions")]),
        );
        assert_eq!(idx.len() + 1, ptr.len(), "{name} columns");
        for (v, l) in idx.iter().enumerate() {
            assert_eq!(
                l,
                &acts[ptr[v]..ptr[v + 1]].to_vec(),
                "{name} {v} marginal index list"
            );
        }
    }
    let sc = &g["action_scores"];
    let (n, s, c) = sc.size3().unwrap();
    let scores = StepScores::new(
        n as usize,
        s as usize,
        c as usize,
        Vec::<f32>::try_from(sc.flatten(0, -1)).unwrap(),
    );
    let close = |a: &StepScores, t: &Tensor, what: &str| {
        let b = Vec::<f32>::try_from(t.flatten(0, -1)).unwrap();
        let d = a
            .data
            .iter()
            .zip(&b)
            .map(|(x, y)| (x - y).abs())
            .fold(0f32, f32::max);
        assert!(d < 1e-6, "{what} differ by {d}");
    };
    let probs = scores.softmax();
    close(&probs, &g["action_probs"], "action probabilities");
    close(
        &probs.marginalize(&marginal_indexes(&table, true)),
        &g["verb_scores"],
        "verb marginals",
    );
    close(
        &probs.marginalize(&marginal_indexes(&table, false)),
        &g["noun_scores"],
        "noun marginals",
    );

    let labels = ints(&g["action_labels"]);
    let times: Vec<f64> = j["anticipation_times_s"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap().parse().unwrap())
        .collect();
    let m = evaluate(&scores, &labels, &table, Some(&many), &times, Some(&times));
    let f64s = |v: &serde_json::Value| {
        v.as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect::<Vec<_>>()
    };
    for (k, got) in [
        ("verb", &m.top1.verb),
        ("noun", &m.top1.noun),
        ("action", &m.top1.action),
    ] {
        assert_eq!(got, &f64s(&j["top1"][k]), "top-1 {k}");
    }
    for (k, got) in [
        ("verb", &m.top5.verb),
        ("noun", &m.top5.noun),
        ("action", &m.top5.action),
    ] {
        assert_eq!(got, &f64s(&j["top5"][k]), "top-5 {k}");
    }
    let r = m.many_shot_recall5.as_ref().unwrap();
    for (k, got) in [("verb", &r.verb), ("noun", &r.noun), ("action", &r.action)] {
        assert_eq!(
            got,
            &f64s(&j["mean_top5_recall_many_shot"][k]),
            "many-shot recall {k}"
        );
    }
    let all = [
        ("verb", &m.top5_hits.verb),
        ("noun", &m.top5_hits.noun),
        ("action", &m.top5_hits.action),
    ];
    let verb_l: Vec<usize> = labels.iter().map(|&a| table.actions[a].verb).collect();
    let noun_l: Vec<usize> = labels.iter().map(|&a| table.actions[a].noun).collect();
    for ((k, hits), l) in all.iter().zip([&verb_l, &noun_l, &labels]) {
        assert_eq!(
            mean_topk_recall(hits, l, None),
            f64s(&j["mean_top5_recall_all_classes"][k]),
            "all-class recall {k}"
        );
    }
    let tta = m.tta5.as_ref().unwrap();
    assert_eq!(
        [tta.verb, tta.noun, tta.action],
        [
            j["mean_tta5"]["verb"].as_f64().unwrap(),
            j["mean_tta5"]["noun"].as_f64().unwrap(),
            j["mean_tta5"]["action"].as_f64().unwrap()
        ]
    );
}
