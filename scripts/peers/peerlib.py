"""What the peer scripts share: the median of timed calls and writing their one JSON result."""
import json
import time


def median(v):
    v = sorted(v)
    return v[len(v) // 2]


def timed(reps, f):
    """Median seconds of `reps` calls of `f` after one warm-up."""
    s = []
    for r in range(max(reps, 1) + 1):
        t0 = time.perf_counter()
        f()
        if r > 0:
            s.append(time.perf_counter() - t0)
    return median(s)


def emit(out, path=None):
    """Prints the result and, with `path`, writes it there (read by `experiments bench --*-peer`)."""
    out = dict(out, measured_at=time.strftime("%Y-%m-%dT%H:%M:%S%z"))
    text = json.dumps(out, indent=2)
    print(text)
    if path:
        with open(path, "w") as fh:
            fh.write(text + "\n")
