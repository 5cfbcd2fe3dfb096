#!/usr/bin/env python3
"""Reads an HM-cache LMDB export the way the reference RU-LSTM reads a modality, and checks it.

    python3 scripts/check_export.py EXPORT CACHE SPLIT_CSV [SPLIT_CSV ...] [--training TRAINING_CSV]

For every clip of the cache found in the split CSVs (RU-LSTM's training.csv / validation.csv), it
samples the frames with the reference's own formulas (SequenceDataset.__sample_frames_past for
anticipation, np.linspace for early recognition), reads each key with `lmdb` as
`read_representations` does (`np.frombuffer(value, 'float32')`), and compares the value with the
HDF5 cache (h5py) under the export's rule: the value of the first clip in sorted id order whose
step at that frame is valid, zeros where none is. It also checks validity.csv and, with
--training, training_mean.json. Prints a JSON report; exits 1 on any missing key or difference.
Needs numpy, h5py and lmdb (the reference pins lmdb 1.4.1).
"""
import argparse
import csv
import glob
import json
import sys

import h5py
import lmdb
import numpy as np


def sample_frames_past(point, time_step=0.25, sequence_length=14, fps=30):
    # RU-LSTM's SequenceDataset.__sample_frames_past, operation by operation
    time_stamps = np.arange(time_step, time_step * (sequence_length + 1), time_step)[::-1]
    end_time_stamp = point / fps
    time_stamps = end_time_stamp - time_stamps
    frames = np.floor(time_stamps * fps).astype(int)
    if frames.max() >= 1:
        frames[frames < 1] = frames[frames >= 1].min()
    return frames


def action_frames(start, end, action_samples=8):
    return np.linspace(start, end, action_samples + 1, dtype=int)[1:]


def read_split(path):
    # RU-LSTM's CSVs: no header, id, video, start, end, verb, noun, action
    rows = {}
    with open(path, newline="") as f:
        for r in csv.reader(f):
            if r:
                r = [c.strip() for c in r]
                rows[r[0]] = (r[1], int(r[2]), int(r[3]))
    return rows


def task_of(step):
    return step.split(" ")[0] if step.startswith("anticipation") else "early recognition"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("export")
    ap.add_argument("cache")
    ap.add_argument("splits", nargs="+")
    ap.add_argument("--training")
    a = ap.parse_args()

    # the cache, as h5py reads it
    clips, steps, dim = {}, None, None
    for path in sorted(glob.glob(a.cache + "/shard-*.h5")):
        with h5py.File(path, "r") as h:
            meta = json.loads(h.attrs["meta"])
            steps, dim = meta["steps"], meta["dim"]
            for i, clip in enumerate(h["clip_ids"].asstr()[:]):
                clips[clip] = (h["videos"].asstr()[i], h["features"][i], h["valid"][i].astype(bool), h["frames"][i])
    rows = {}
    for s in a.splits:
        rows.update(read_split(s))

    # the frames the reference reads for each clip and cached step
    report = {"clips": 0, "keys_read": 0, "missing": [], "differing": [], "frame_mismatch": [], "zero_keys": 0, "early_clips": 0, "invalid_steps": 0}
    wanted = {}  # key -> [(clip, valid, feature)]
    for clip in sorted(clips):
        video, feats, valid, frames = clips[clip]
        if clip not in rows:
            continue
        v, start, end = rows[clip]
        assert v == video, (clip, v, video)
        past = sample_frames_past(start)
        if past.min() < 1:
            continue  # the reference discards the clip
        report["clips"] += 1
        report["early_clips"] += int(start < 6 * 30)
        er = action_frames(start, end)
        for k, name in enumerate(steps):
            # steps are named by time before the start ("anticipation 1.00 s": the 14 past frames
            # are 3.50 s .. 0.25 s, oldest first) or by observed fraction ("early recognition 25.0 %")
            if name.startswith("anticipation"):
                frame = int(past[round((3.5 - float(name.split()[1])) / 0.25)])
            else:
                frame = int(er[round(float(name.split()[2]) / 12.5) - 1])
            if int(frames[k]) != frame:
                report["frame_mismatch"].append([clip, name, int(frames[k]), frame])
            report["invalid_steps"] += int(not valid[k])
            key = "%s_frame_%010d.jpg" % (video, frame)
            wanted.setdefault(key, []).append((clip, bool(valid[k]), feats[k]))

    env = lmdb.open(a.export, readonly=True, lock=False)
    with env.begin() as txn:
        for key, cands in sorted(wanted.items()):
            dd = txn.get(key.strip().encode("utf-8"))
            if dd is None:
                report["missing"].append(key)
                continue
            data = np.frombuffer(dd, "float32")
            report["keys_read"] += 1
            first_valid = [c for c in sorted(cands, key=lambda c: c[0]) if c[1]]
            expected = first_valid[0][2] if first_valid else np.zeros(dim, dtype=np.float32)
            report["zero_keys"] += int(not first_valid)
            if data.shape != (dim,) or not np.array_equal(data, expected):
                report["differing"].append(key)

    # the validity sidecar: one row per key, valid exactly where a clip had a valid step
    sidecar = {}
    with open(a.export + "/validity.csv", newline="") as f:
        for r in csv.DictReader(f):
            sidecar[r["key"]] = r
    report["sidecar_disagrees"] = [k for k, c in wanted.items() if k not in sidecar or (sidecar[k]["valid"] == "1") != any(x[1] for x in c)]

    if a.training:
        train_ids = set(read_split(a.training))
        sums = {}
        for clip, (video, feats, valid, frames) in clips.items():
            if clip in train_ids:
                for k, name in enumerate(steps):
                    if valid[k]:
                        n, s = sums.get(task_of(name), (0, np.zeros(dim)))
                        sums[task_of(name)] = (n + 1, s + feats[k].astype(np.float64))
        with open(a.export + "/training_mean.json") as f:
            means = json.load(f)
        report["training_mean_ok"] = sorted(means) == sorted(sums) and all(
            means[t]["rows"] == n and np.allclose(means[t]["mean"], s / n, rtol=1e-6, atol=1e-7) for t, (n, s) in sums.items())

    print(json.dumps(report))
    bad = report["missing"] or report["differing"] or report["frame_mismatch"] or report["sidecar_disagrees"] or not report.get("training_mean_ok", True)
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
