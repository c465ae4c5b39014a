"""The Python side of crates/run/tests/python_loader.rs: loads each checkpoint the
harness saved with `coinbench.load_checkpoint`, runs it on the frames the harness ran
it on, and compares with the harness's actions.

  python loader_parity.py CASES.json

CASES.json: {"cases": [{"name", "checkpoint", "io"}], "refusals": [{"name", "checkpoint"}]}.
`io` is a safetensors file of `frames` (N×3×H×W×3 uint8), `proprio` (N×P, absent where
the task has none), `actions` (the harness's, N×A) and `actions_swapped` (the harness's
on the same histories with their two oldest frames swapped: how far a wrong frame
order moves the actions). Each refusal is a directory the loader must refuse.

Prints one JSON object: per case the relative error ‖ours − harness‖ / ‖harness‖, the
largest absolute difference and the relative distance of ours to `actions_swapped`;
per refusal the loader's error message (null if it loaded).
"""

import json
import sys

import torch
from safetensors.torch import load_file

import coinbench


def relative(a, b):
    return ((a.double() - b.double()).norm() / b.double().norm().clamp_min(1e-30)).item()


def compare(case):
    model = coinbench.load_checkpoint(case["checkpoint"])
    io = load_file(case["io"])
    with torch.no_grad():
        ours = model(io["frames"], io.get("proprio"))
    return {
        "name": case["name"],
        "model": str(model.model_id),
        "rel_err": relative(ours, io["actions"]),
        "max_abs": (ours - io["actions"]).abs().max().item(),
        "swapped_rel_err": relative(ours, io["actions_swapped"]),
    }


def refusal(case):
    try:
        coinbench.load_checkpoint(case["checkpoint"])
    except (coinbench.CheckpointError, ValueError) as e:
        return {"name": case["name"], "error": f"{type(e).__name__}: {e}"}
    return {"name": case["name"], "error": None}


def main():
    torch.set_num_threads(2)
    with open(sys.argv[1]) as f:
        cases = json.load(f)
    report = {"cases": [compare(c) for c in cases["cases"]], "refusals": [refusal(c) for c in cases["refusals"]]}
    print(json.dumps(report))


if __name__ == "__main__":
    main()
