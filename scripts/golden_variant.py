#!/usr/bin/env python3
"""Writes a variant of the golden sets with other sizes, to check that the parity tests read every
size and name from the manifests (`UNIHAND_SHARED=OUT cargo test ... --test golden_parity`).

    python3 scripts/golden_variant.py FIXTURES OUT

FIXTURES holds golden/ (the public sets; tests/fixtures or any folder laid out like it); OUT
receives golden/{unihand,rulstm} and a link to FIXTURES/data. What changes, in golden/unihand only:
  * timestep_embedding.npz: dims 12, 20 and 9 (odd), 7 float timesteps, `emb_int_dim12`;
  * q_sample_partial.npz: B = 3, L = 7, D = 5, other timesteps and masks, and gap 50, which
    does not divide 999: the loop visits 999, 949, ..., 49 (20 steps) and never reaches t = 0.
Every other file is copied unchanged. The new arrays are computed here with NumPy in float32,
following the formulas and operation order that golden/unihand/README.md states for the
reference code. They are a check set for the test harness, not outputs of the reference code.
"""
import json
import shutil
import sys
from pathlib import Path

import numpy as np

F = np.float32


def embedding(t, dim, max_period):
    half = dim // 2
    freqs = np.exp(np.arange(half, dtype=F) * F(-np.log(max_period)) / F(half)).astype(F)
    args = t.astype(F)[:, None] * freqs[None, :]
    emb = np.concatenate([np.cos(args), np.sin(args)], axis=-1).astype(F)
    if dim % 2:
        emb = np.concatenate([emb, np.zeros_like(emb[:, :1])], axis=-1)
    return emb, freqs


def masks(obs_len, nframes, length):
    idx = np.arange(length)[None, :]
    obs = (idx < np.array(obs_len)[:, None]).astype(F)
    unobs = ((idx >= np.array(obs_len)[:, None]) & (idx < np.array(nframes)[:, None])).astype(F)
    return obs, unobs, obs + unobs, (1 - obs).astype(F)


def q_sample_partial(sched, rng):
    """Arrays of q_sample_partial.npz at other sizes and gap 50 (see the golden README, section 4)."""
    big_t, b, length, d, gap = 1000, 3, 7, 5, 50
    t = np.array([0, 13, 999], dtype=np.int64)
    train_t = np.array([0, 2, 640], dtype=np.int64)
    obs_len, nframes = [1, 2, 4], [7, 6, 7]
    ex = lambda name, idx: sched[f"T{big_t}.spaced.{name}"][idx].astype(F)[:, None, None]
    obs, unobs, valid, future = masks(obs_len, nframes, length)
    a = {"mask_observed": obs, "mask_unobserved": unobs, "mask_valid": valid, "mask_future": future}
    for k in ["x_start", "noise", "x0_hat", "step_noise", "train_model_output", "train_noise_xstart", "train_noise", "loop_x_init"]:
        a[k] = rng.standard_normal((b, length, d)).astype(F)
    a["t"], a["train_t"] = t, train_t

    def q_sample(x, tt, noise, mask):
        out = ex("sqrt_alphas_cumprod", tt) * x + ex("sqrt_one_minus_alphas_cumprod", tt) * noise
        return out if mask is None else np.where(mask[..., None] == 0, x, out).astype(F)

    def pmv(x0, x, tt, clip):
        x0 = np.clip(x0, -1, 1) if clip else x0
        mean = ex("posterior_mean_coef1", tt) * x0 + ex("posterior_mean_coef2", tt) * x
        var = np.broadcast_to(ex("model_variance", tt), x.shape).astype(F)
        logv = np.broadcast_to(ex("model_log_variance", tt), x.shape).astype(F)
        return mean.astype(F), var, logv, x0

    def p_sample(x0, x, tt, noise, anchor, observed):
        mean, _, logv, _ = pmv(x0, x, tt, False)
        nonzero = (tt != 0).astype(F)[:, None, None]
        s = (mean + nonzero * np.exp(F(0.5) * logv) * noise).astype(F)
        return np.where(observed[..., None] == 1, anchor, s).astype(F), mean

    a["x_t_nomask"] = q_sample(a["x_start"], t, a["noise"], None)
    x_t = q_sample(a["x_start"], t, a["noise"], future)
    a["x_t"] = x_t
    a["model_received_timesteps"] = (t.astype(F) * F(1000.0 / big_t)).astype(F)
    for clip, p in [(False, "pmv"), (True, "pmv_clip")]:
        mean, var, logv, x0 = pmv(a["x0_hat"], x_t, t, clip)
        a[f"{p}.mean"], a[f"{p}.variance"], a[f"{p}.log_variance"], a[f"{p}.pred_xstart"] = mean, var, logv, x0
    a["p_sample.sample"], a["p_sample.greedy_mean"] = p_sample(a["x0_hat"], x_t, t, a["step_noise"], a["x_start"], obs)
    a["p_sample.pred_xstart"] = a["x0_hat"]

    idx = np.arange(big_t - 1, -1, -gap, dtype=np.int64)
    a["loop_gap"], a["loop_indices"] = np.array([gap], dtype=np.int64), idx
    a["loop_noise"] = rng.standard_normal((len(idx), b, length, d)).astype(F)
    x, samples = a["loop_x_init"], []
    for k, ti in enumerate(idx):
        tt = np.full(b, ti, dtype=np.int64)
        ts = (tt.astype(F) * F(1000.0 / big_t))[:, None, None]
        x0 = (F(0.5) * np.tanh(x) + ts * F(0.0005)).astype(F)
        x, _ = p_sample(x0, x, tt, a["loop_noise"][k], a["loop_x_init"], obs)
        samples.append(x)
    a["loop.samples"], a["loop.final"] = np.stack(samples), x

    noise0 = F(sched[f"T{big_t}.spaced.sqrt_one_minus_alphas_cumprod"][0])
    xp = (a["x_start"] + a["train_noise_xstart"] * noise0).astype(F)
    a["train.x_start_perturbed"] = xp
    a["train.x_t"] = q_sample(xp, train_t, a["train_noise"], future)
    a["train.model_received_timesteps"] = train_t.astype(F)
    m = valid[..., None]
    mse = ((xp * m - a["train_model_output"] * m) ** 2).mean(axis=(1, 2))
    t0 = ((a["x_start"] * m - a["train_model_output"] * m) ** 2).mean(axis=(1, 2))
    a["train.mse_r"] = np.where(train_t == 0, t0, mse).astype(F)
    c = F(sched[f"T{big_t}.spaced.sqrt_alphas_cumprod"][big_t - 1])
    a["train.tT_loss_r"] = ((xp * c) ** 2).mean(axis=(1, 2)).astype(F)
    a["train.rec_feature_r"] = a["train_model_output"]
    config = {"T": big_t, "noise_schedule": "sqrt", "B": b, "L": length, "D": d, "t": t.tolist(), "obs_len": obs_len,
              "nframes": nframes, "gap": gap, "train_t": train_t.tolist(), "loop_steps": len(idx),
              "loop_stub_model": "0.5*tanh(x) + 0.0005*ts"}
    return a, config


def listing(arrays):
    return {k: {"shape": list(v.shape), "dtype": str(v.dtype)} for k, v in arrays.items()}


def main():
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    fixtures, out = Path(sys.argv[1]), Path(sys.argv[2])
    src, dst = fixtures / "golden", out / "golden"
    if dst.exists():
        shutil.rmtree(dst)
    for name in ("rulstm", "unihand"):
        # the source may be read-only (a mounted copy): copy the bytes, not the modes
        shutil.copytree(src / name, dst / name, copy_function=shutil.copyfile)
        for p in [dst / name, *(dst / name).iterdir()]:
            p.chmod(0o755 if p.is_dir() else 0o644)
    data = out / "data"
    if not data.exists():
        data.symlink_to((fixtures / "data").resolve())
    uni = dst / "unihand"
    manifest = json.loads((uni / "manifest.json").read_text())
    rng = np.random.default_rng(20261216)

    t = np.array([0.0, 1.0, 9.0, 250.5, 999.0, 0.25, 612.0], dtype=F)
    t_int = np.array([0, 3, 999], dtype=np.int64)
    emb = {"t": t, "t_int": t_int}
    for dim in [12, 20, 9]:
        emb[f"emb_dim{dim}"], emb[f"freqs_dim{dim}"] = embedding(t, dim, 10000.0)
    emb["emb_int_dim12"], _ = embedding(t_int, 12, 10000.0)
    np.savez(uni / "timestep_embedding.npz", **emb)
    manifest["files"]["timestep_embedding.npz"] = {"config": {"dims": [12, 20, 9], "max_period": 10000}, "arrays": listing(emb)}

    sched = dict(np.load(uni / "schedule.npz"))
    q, config = q_sample_partial(sched, rng)
    np.savez(uni / "q_sample_partial.npz", **q)
    entry = manifest["files"]["q_sample_partial.npz"]
    entry["config"], entry["arrays"] = config, listing(q)
    entry["input_arrays"] = [k for k in entry.get("input_arrays", []) if k in q]
    entry["output_arrays"] = [k for k in entry.get("output_arrays", []) if k in q]
    manifest["set"] = "variant (NumPy, scripts/golden_variant.py): other sizes, gap 50"
    (uni / "manifest.json").write_text(json.dumps(manifest, indent=1))
    (uni / "README.md").write_text(__doc__ + "\nThe public set's README, for every file copied unchanged:\n\n" + (src / "unihand" / "README.md").read_text())
    print(out)


if __name__ == "__main__":
    main()
