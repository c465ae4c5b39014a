"""The outside reference for `coinbench bench eval`: evaluation the usual Python way.

One env in this process, stepped sequentially; the encoder (timm ViT of the same
size as the Rust model, random weights) and a BatchNorm-MLP policy at batch 1 in
PyTorch eager, with the same 3-frame Flare fusion. Prints one JSON object.

    python bench_python_eval.py SPEC_JSON RENDER_JSON --episodes N --model vit_tiny_patch16_224
"""

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import numpy as np  # noqa: E402
import torch  # noqa: E402

import coinbench_envs  # noqa: E402,F401  (sets MUJOCO_GL before mujoco loads)
from coinbench_envs.common import make  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("spec")
    ap.add_argument("render")
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--model", default="vit_tiny_patch16_224")
    ap.add_argument("--crop", type=int, default=224)
    ap.add_argument("--seed", type=int, default=100)
    args = ap.parse_args()
    spec = json.loads(open(args.spec).read()) if os.path.exists(args.spec) else json.loads(args.spec)
    render = json.loads(args.render)

    import timm

    torch.manual_seed(0)
    encoder = timm.create_model(args.model, pretrained=False, num_classes=0).eval()
    dim = encoder.num_features
    proprio_dim = spec["proprio"]["dim"]
    layers, width = [torch.nn.BatchNorm1d(3 * dim + proprio_dim)], 3 * dim + proprio_dim
    for hidden in (256, 256, 256):
        layers += [torch.nn.Linear(width, hidden), torch.nn.ReLU()]
        width = hidden
    layers.append(torch.nn.Linear(width, spec["action_dim"]))
    policy = torch.nn.Sequential(*layers).eval()
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)

    env = make(spec, render)
    steps = 0
    start = time.perf_counter()
    with torch.no_grad():
        for k in range(args.episodes):
            obs = env.reset(args.seed + k)
            history = []
            done = False
            while not done:
                h, w = obs["pixels"].shape[:2]
                top, left = round((h - args.crop) / 2), round((w - args.crop) / 2)
                crop = obs["pixels"][top : top + args.crop, left : left + args.crop]
                x = torch.from_numpy(np.ascontiguousarray(crop)).permute(2, 0, 1).unsqueeze(0).float() / 255.0
                feature = encoder((x - mean) / std)[0]
                history = (history or [feature, feature])[-2:] + [feature]
                e0, e1, e2 = history
                fused = torch.cat([e1 - e0, e2 - e1, e2, torch.from_numpy(obs["proprio"]).float()]).unsqueeze(0)
                action = policy(fused)[0].numpy()
                obs, _, done, _ = env.step(np.clip(action, -1, 1))
                steps += 1
    wall = time.perf_counter() - start
    env.close()
    print(json.dumps({"env_steps": steps, "wall_s": wall, "steps_per_s": steps / wall, "torch_threads": torch.get_num_threads()}))


if __name__ == "__main__":
    main()
