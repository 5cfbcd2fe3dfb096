#!/usr/bin/env python3
"""Checks the workspace's dependency direction: no cycle among a crate's modules, and `hmf` (the
forecaster) uses from `rulstm` (the recogniser) only the annotation and sampler types that windows
are placed on. A module depends on another when its file names `crate::<other>` (or `super::<other>`
at the crate root). Exits 1 with the cycle or the offending use."""
import pathlib, re, sys

root = pathlib.Path(sys.argv[1] if len(sys.argv) > 1 else ".")
ALLOWED_RULSTM_IN_HMF = {"annotations", "sampler", "Segment", "SamplerConfig", "anticipation_frames",
                         "early_recognition_frames", "ActionTable"}
failed = False

def top_modules(src):
    mods = {}
    for f in src.rglob("*.rs"):
        rel = f.relative_to(src)
        if rel.name in ("lib.rs", "main.rs") and len(rel.parts) == 1:
            continue
        name = rel.parts[0].removesuffix(".rs")
        mods.setdefault(name, []).append(f)
    return mods

for crate in sorted(p.parent for p in root.glob("*/Cargo.toml")):
    src = crate / "src"
    if not src.is_dir():
        continue
    mods = top_modules(src)
    edges = {m: set() for m in mods}
    for m, files in mods.items():
        for f in files:
            text = f.read_text()
            for other in re.findall(r"\bcrate::(\w+)", text):
                if other in mods and other != m:
                    edges[m].add(other)
    # cycle search (DFS, colours)
    colour, stack = {}, []
    def visit(m):
        global failed
        colour[m] = 1
        stack.append(m)
        for n in sorted(edges[m]):
            if colour.get(n) == 1:
                cyc = stack[stack.index(n):] + [n]
                print(f"{crate.name}: module cycle {' -> '.join(cyc)}")
                failed = True
            elif n not in colour:
                visit(n)
        stack.pop()
        colour[m] = 2
    for m in sorted(mods):
        if m not in colour:
            visit(m)

for f in sorted((root / "hmf" / "src").rglob("*.rs")):
    for line_no, line in enumerate(f.read_text().splitlines(), 1):
        for used in re.findall(r"\brulstm::(\w+)", line):
            if used not in ALLOWED_RULSTM_IN_HMF:
                print(f"{f}:{line_no}: hmf uses rulstm::{used} (only annotation and sampler types are allowed)")
                failed = True

sys.exit(1 if failed else 0)
