#!/usr/bin/env python3
"""Times the reference RU-LSTM (fpv-iplab/rulstm, RULSTM/models.py) at its own configuration:
features 1024, hidden 1024, 2,513 classes, dropout 0.8, batch 128, 14 steps; a training step as
its main.py takes it (forward over every step, the last 8 outputs scored by cross-entropy, SGD
lr 0.01 momentum 0.9) and an evaluation batch (eval mode, no gradients).

Usage: python3 scripts/peers/rulstm_reference.py --rulstm PATH/rulstm/RULSTM [--reps 3]
[--threads 2] [--json OUT]. Prints one JSON object (the median seconds of `reps` timed calls
after one warm-up), read by `experiments bench rulstm --rulstm-peer OUT`. Needs PyTorch
(`pip install torch==2.13.0`); the reference's code is the user's own checkout, not shipped here.
"""
import argparse
import os
import platform
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from peerlib import emit, timed  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rulstm", required=True, help="the reference's RULSTM folder (models.py)")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", help="also write the result here")
    a = ap.parse_args()
    import torch
    import torch.nn.functional as F

    sys.path.insert(0, a.rulstm)
    try:
        from models import RULSTM
    except ImportError as e:
        sys.exit(f"{a.rulstm}: cannot import RULSTM from models.py ({e})")
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    b, t, f, h, c, s_ant = 128, 14, 1024, 1024, 2513, 8
    model = RULSTM(c, f, h, 0.8)
    opt = torch.optim.SGD(model.parameters(), lr=0.01, momentum=0.9)
    x = torch.randn(b, t, f)
    y = torch.randint(c, (b,))

    def train_step():
        model.train()
        preds = model(x)[:, -s_ant:, :].contiguous()
        labels = y.view(-1, 1).expand(-1, s_ant).contiguous().view(-1)
        loss = F.cross_entropy(preds.view(-1, c), labels)
        opt.zero_grad()
        loss.backward()
        opt.step()

    def eval_batch():
        model.eval()
        with torch.no_grad():
            model(x)

    out = {
        "peer": "reference RU-LSTM (fpv-iplab/rulstm, RULSTM/models.py)",
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "mkldnn": torch.backends.mkldnn.is_available(),
        "machine": platform.processor() or platform.machine(),
        "reps": a.reps,
        "sizes": {"batch": b, "steps": t, "features": f, "hidden": h, "classes": c, "dropout": 0.8},
        "train_s": timed(a.reps, train_step),
        "eval_s": timed(a.reps, eval_batch),
    }
    emit(out, a.json)


if __name__ == "__main__":
    main()
