#!/usr/bin/env python3
"""Times MMTwin (IRMVLab/MMTwin, the public predecessor of Uni-Hand) through its own training and
evaluation loop (`netscripts.epoch_feat.TrainEvalLoop.epoch_pass`) on random inputs of its own
shapes, at its default sizes (width 1024, 2 HTP layers, 6 EM layers, AdamW, HTP gap 9 = 112
visits, EM gap 999 = 2 visits), with the batch and window of `experiments bench unihand --preset
paper` (64 windows of 10 observed + 4 future frames) unless told otherwise.

What is timed: a training step (the time between two batches of `epoch_pass(train=True)`, its
logging included) and a sampling run (`epoch_pass(train=False)` on one batch: the EM and HTP
sampling loops and its ADE/FDE), with the HTP loop's denoiser calls counted so that a visit's
time is the HTP loop's time over its visits.

Usage: python3 scripts/peers/mmtwin_step.py --mmtwin PATH/MMTwin [--batch 64] [--past 10]
[--future 4] [--reps 2] [--threads 2] [--gap 9] [--json OUT]. Needs PyTorch and einops; the
MMTwin checkout is the user's own, not shipped here. Three changes make it run on one CPU
process, none in the timed arithmetic: its own `dist_util.setup_dist()` makes a one-process
gloo group on localhost, DistributedDataParallel (which takes no CPU device ids) is replaced by
the bare module, and the checkpoint save at the end of a training pass is skipped (snapshot
beyond the epoch).
"""
import argparse
import os
import platform
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from peerlib import emit, median  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--mmtwin", required=True, help="the MMTwin checkout (basic_utils.py, models/, netscripts/)")
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--past", type=int, default=10)
    ap.add_argument("--future", type=int, default=4)
    ap.add_argument("--reps", type=int, default=2, help="timed training steps after one warm-up")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--gap", type=int, default=9, help="HTP sampling gap (9: 112 visits)")
    ap.add_argument("--json", help="also write the result here")
    a = ap.parse_args()

    import torch

    torch.set_num_threads(a.threads)
    if a.json:
        a.json = os.path.abspath(a.json)
    a.mmtwin = os.path.abspath(a.mmtwin)
    os.chdir(a.mmtwin)  # its modules read options/ and write logs relative to it
    sys.path.insert(0, a.mmtwin)
    try:
        from options import expopts
        from basic_utils import create_model_and_diffusion, homo_create_model_and_diffusion
        from models.step_sample import create_named_schedule_sampler
        from netscripts.get_optimizer import get_optimizer
        from models.utils import dist_util
        import netscripts.epoch_feat as epoch_feat
    except ImportError as e:
        sys.exit(f"{a.mmtwin}: cannot import MMTwin's modules ({e})")

    # its own one-process group (gloo on localhost; the loss-aware sampler gathers over it), and
    # the bare modules instead of DDP wrappers, which take no CPU device ids
    dist_util.setup_dist()
    epoch_feat.DDP = lambda module, **_: module

    parser = argparse.ArgumentParser()
    expopts.add_nets_opts(parser)
    expopts.add_data_opts(parser)
    expopts.add_traineval_opts(parser)
    expopts.add_exp_opts(parser)
    args = parser.parse_args([])
    args.batch_size = a.batch
    args.infer_gap = a.gap + 1  # the loop samples with gap infer_gap - 1
    torch.manual_seed(0)

    htp_keys = ["vl_dim", "patch_dim", "loc_feat_dim", "glip_feat_dim", "target_dim", "n_layers",
                "diffusion_steps", "noise_schedule", "learn_sigma", "timestep_respacing",
                "predict_xstart", "rescale_timesteps", "sigma_small", "rescale_learned_sigmas", "use_kl"]
    (htp_denoise, pre_encoder, htp_diffusion, post_decoder, motion_encoder, loc_encoder,
     glip_encoder, voxel_encoder, occ_feat_encoder) = create_model_and_diffusion(
        **{k: getattr(args, k) for k in htp_keys})
    em_keys = {"feat_dim": "em_feat_dim", "n_layers": "em_n_layers", "diffusion_steps": "em_diffusion_steps",
               "noise_schedule": "em_noise_schedule", "learn_sigma": "em_learn_sigma",
               "timestep_respacing": "em_timestep_respacing", "predict_xstart": "em_predict_xstart",
               "rescale_timesteps": "em_rescale_timesteps", "sigma_small": "em_sigma_small",
               "rescale_learned_sigmas": "em_rescale_learned_sigmas", "use_kl": "em_use_kl"}
    homo_denoise, homo_diffusion = homo_create_model_and_diffusion(
        **{k: getattr(args, v) for k, v in em_keys.items()})

    b, frames = a.batch, a.past + a.future
    ratio = (a.past + 0.5) / frames  # floor(frames * ratio) = past observed frames
    grid = args.grid_size
    sample = (
        ["clip"] * b,
        torch.zeros(b, 1),  # the clip itself is not read by the loop
        torch.zeros(b, frames, 4, 4),
        torch.full((b,), frames, dtype=torch.long),
        torch.rand(b, frames, 3) - 0.5,
        torch.randn(b, frames, args.vl_dim, 7, 12),
        torch.randn(b, frames, 3, 3) * 0.01 + torch.eye(3),
        (torch.rand(b, grid, grid, grid, 4) > 0.9).float(),
    )

    class Batches:
        """`n` copies of the sample, with the time at each hand-out."""

        def __init__(self, n):
            self.n, self.stamps = n, []

        def __len__(self):
            return self.n

        def __iter__(self):
            for _ in range(self.n):
                self.stamps.append(time.perf_counter())
                yield sample
            self.stamps.append(time.perf_counter())

    train_batches = Batches(a.reps + 1)
    optimizer, scheduler = get_optimizer(
        args, pre_encoder=pre_encoder, model_denoise=htp_denoise, homo_denoise=homo_denoise,
        post_decoder=post_decoder, loc_encoder=loc_encoder, glip_encoder=glip_encoder,
        voxel_encoder=voxel_encoder, occ_feat_encoder=occ_feat_encoder,
        train_loader=train_batches, motion_encoder=motion_encoder)
    samplers = [create_named_schedule_sampler(args.schedule_sampler, d) for d in (htp_diffusion, homo_diffusion)]
    log_dir = tempfile.mkdtemp(prefix="mmtwin-bench-")

    def loop(loader, evaluate):
        return epoch_feat.TrainEvalLoop(
            epochs=1, snapshot=10**9, loader=loader, evaluate=evaluate, use_cuda=False,
            optimizer=optimizer, scheduler=scheduler, pre_encoder=pre_encoder,
            model_denoise=htp_denoise, homo_denoise=homo_denoise, htp_diffusion=htp_diffusion,
            homo_diffusion=homo_diffusion, post_decoder=post_decoder, motion_encoder=motion_encoder,
            loc_encoder=loc_encoder, glip_encoder=glip_encoder, voxel_encoder=voxel_encoder,
            occ_feat_encoder=occ_feat_encoder, htp_schedule_sampler=samplers[0],
            homo_schedule_sampler=samplers[1], resume=None, log_dir=log_dir, ratio=ratio,
            infer_gap=args.infer_gap, em_infer_gap=args.em_infer_gap,
            losses_homo_w=args.losses_homo_w, losses_reg_w=args.losses_reg_w,
            losses_angle_w=args.losses_angle_w, test_space="3d")

    for m in (pre_encoder, htp_denoise, homo_denoise, post_decoder, motion_encoder, loc_encoder,
              glip_encoder, voxel_encoder, occ_feat_encoder):
        m.train()
    loop(train_batches, False).epoch_pass(0, "train", train=True)
    steps = [t1 - t0 for t0, t1 in zip(train_batches.stamps, train_batches.stamps[1:])]

    for m in (pre_encoder, htp_denoise, homo_denoise, post_decoder, motion_encoder, loc_encoder,
              glip_encoder, voxel_encoder, occ_feat_encoder):
        m.eval()
    calls = {"htp": 0}
    forward = htp_denoise.forward

    def counted(*args_, **kw):
        calls["htp"] += 1
        return forward(*args_, **kw)

    htp_denoise.forward = counted
    htp_loop = htp_diffusion.p_sample_loop
    spent = {}

    def timed_loop(*args_, **kw):
        t0 = time.perf_counter()
        out = htp_loop(*args_, **kw)
        spent["htp"] = time.perf_counter() - t0
        return out

    htp_diffusion.p_sample_loop = timed_loop
    eval_batches = Batches(1)
    t0 = time.perf_counter()
    loop(eval_batches, True).epoch_pass(0, "traj", train=False)
    sampling_run = time.perf_counter() - t0

    out = {
        "peer": "MMTwin (IRMVLab/MMTwin, netscripts/epoch_feat.py TrainEvalLoop.epoch_pass)",
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "machine": platform.processor() or platform.machine(),
        "sizes": {"batch": b, "past": a.past, "future": a.future, "width": args.target_dim,
                  "htp_layers": args.n_layers, "em_layers": args.em_n_layers, "htp_gap": a.gap},
        "train_steps_s": steps[1:],
        "train_s": median(steps[1:]),
        "warmup_step_s": steps[0],
        "sampling_run_s": sampling_run,
        "htp_visits": calls["htp"],
        "htp_loop_s": spent.get("htp"),
        "visit_s": spent["htp"] / calls["htp"] if calls["htp"] else None,
    }
    emit(out, a.json)


if __name__ == "__main__":
    main()
