"""The project's jitted stage-1 step beside the same step in eager PyTorch, as JSON.

python benchmarks/compare_pytorch.py --cache CACHE [--configs 64:2000,2000,500 ...] [--steps 3]
    [--method ours] [--default-allocator]

CPU torch comes with the `bench` extra (python -m pip install -e '.[bench]').

The PyTorch step is written from the paper (Sec. 3 and 3.4) as a competent PyTorch user would
write it: the pose compressors and the UNet with untied biases as `nn.Conv2d` + bias
parameters, the decoder's weight-normalised `nn.Linear`s with `nn.Softplus(beta=100,
threshold=20)`, the k-NN by `torch.cdist` + `topk`, the query gradient by
`torch.autograd.grad(create_graph=True)`, the IGR loss, `backward` and `torch.optim.Adam`, on
the same number of threads as XLA. Everything that does not depend on the parameters (posing
the body, the localised pose features and their UV maps, the points in the root frame) is
computed once before timing and handed to it, which only favours PyTorch: the project's step
computes all of it, window sampling included, every step.

Each configuration is UV resolution : surface,perturbed,uniform points. Printed per
configuration: seconds per step of each (the median of --steps steps after two warm-up steps,
the two timed alternately, since step times on a shared machine drift by tens of percent),
the ratio (PyTorch / project), the project step's FLOPs from XLA's cost analysis, and the
achieved fraction of this machine's f32 matmul peak, measured in the same run. Both steps run
in one process, so `autoavatar_jax.host.keep_freed_host_memory` (which the project's commands
apply) serves PyTorch's allocations too; --default-allocator times both without it.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

from autoavatar_jax.host import add_allocator_flag, allocator_choice

# Before numpy, jax and torch start their threads (autoavatar_jax.host).
HOST_ALLOCATOR = allocator_choice(sys.argv)

import jax
import jax.numpy as jnp
import numpy as np
import torch
from torch import nn
from torch.nn.utils.parametrizations import weight_norm
from train_step import stand_in_caches

from autoavatar_jax.body.uv import to_uv
from autoavatar_jax.configs import get_config
from autoavatar_jax.data.cache import Cache
from autoavatar_jax.data.pipeline import PointCounts, sample_window
from autoavatar_jax.model import features as F
from autoavatar_jax.model.autoavatar import posed_frame
from autoavatar_jax.runs import init_state
from autoavatar_jax.train import _bookkeeping_free, _jitted_update, load_training_data, train_step

DEFAULT_CONFIGS = ("64:2000,2000,500", "128:2000,2000,500", "64:10000,10000,2000", "128:10000,10000,2000",
                   "256:10000,10000,2000")


# --- the PyTorch step ------------------------------------------------------------------------


class UntiedConv(nn.Module):
    def __init__(self, c_in, c_out, kernel, stride, resolution):
        super().__init__()
        self.conv = nn.Conv2d(c_in, c_out, kernel, stride=stride, padding=kernel // 2, bias=False)
        self.bias = nn.Parameter(torch.zeros(c_out, -(-resolution // stride), -(-resolution // stride)))

    def forward(self, x):
        return self.conv(x) + self.bias


class Block(nn.Module):
    def __init__(self, c_in, c_out, resolution, kernel=3, down=False, up=False):
        super().__init__()
        self.up = up
        resolution = resolution * 2 if up else resolution
        mid = c_out if up else c_in
        stride = 2 if down else 1
        self.conv1 = UntiedConv(c_in, mid, kernel, 1, resolution)
        self.conv2 = UntiedConv(mid, c_out, kernel, stride, resolution)
        self.skip = nn.Conv2d(c_in, c_out, 1, stride=stride, bias=False)
        self.act = nn.LeakyReLU(0.2)

    def forward(self, x):
        if self.up:
            x = nn.functional.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False)
        return self.act(self.conv2(self.act(self.conv1(x)))) + self.skip(x)


class UNet(nn.Module):
    def __init__(self, c_in, resolution, c_out=64):
        super().__init__()
        down, up = (64, 128, 256, 256, 256), (256, 256, 128, 64)
        self.inp = Block(c_in, down[0], resolution)
        self.down = nn.ModuleList(Block(down[i - 1], down[i], resolution // 2 ** (i - 1), down=True)
                                  for i in range(1, len(down)))
        self.ups = nn.ModuleList()
        c, r = down[-1], resolution // 2 ** (len(down) - 1)
        for f in up:
            self.ups.append(Block(c, f, r, up=True))
            c, r = f, r * 2
        self.out = nn.Conv2d(up[-1], c_out, 1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, x):
        y = self.inp(x)
        skips = [y]
        for block in self.down:
            y = block(y)
            skips.append(y)
        skips.pop()
        for block in self.ups:
            y = block(y) + skips.pop()
        return torch.tanh(self.out(y))


class Decoder(nn.Module):
    def __init__(self, hidden=128, channels=64):
        super().__init__()
        self.first = weight_norm(nn.Linear(18 + channels, hidden))
        self.second = weight_norm(nn.Linear(hidden, hidden))
        self.logit = nn.Linear(hidden, 1)
        self.pooled = weight_norm(nn.Linear(hidden, hidden))
        self.out = nn.Linear(hidden, 1)
        self.act = nn.Softplus(beta=100, threshold=20)
        self.frequencies = 2.0 ** torch.arange(4)

    def forward(self, features, distance, cosine):
        geometry = torch.stack([cosine, distance], dim=-1)
        angles = self.frequencies[:, None] * geometry[..., None, :]
        encoded = torch.cat([geometry, torch.stack([torch.sin(angles), torch.cos(angles)], dim=-2).flatten(-3)], dim=-1)
        x = self.act(self.second(self.act(self.first(torch.cat([encoded, features], dim=-1)))))
        weights = torch.softmax(self.logit(x)[..., 0], dim=-1)
        pooled = torch.einsum("pk,pkc->pc", weights, x)
        return self.out(self.act(self.pooled(pooled)))[..., 0]


class TorchAutoAvatar(nn.Module):
    """The `ours` network of the paper: compressors, UNet, k-NN decoder."""

    def __init__(self, resolution, history=3, compressed=32, channels=64, hidden=128):
        super().__init__()
        self.pose = Block(92, compressed, resolution, kernel=1)
        self.derivative = Block(98, compressed, resolution, kernel=1)
        self.unet = UNet(history + compressed * (history + 1), resolution, channels)
        self.decoder = Decoder(hidden, channels)


def torch_step_fn(net, optimizer, inputs, k: int, counts):
    """One stage-1 step on precomputed, parameter-free inputs (see the module docstring)."""
    s = inputs["resolution"]

    def step():
        optimizer.zero_grad(set_to_none=True)
        pose_map = net.pose(inputs["pose_uv"])
        derivative_maps = net.derivative(inputs["derivative_uv"])
        x = torch.cat([inputs["height_uv"], pose_map, derivative_maps.reshape(1, -1, s, s)], dim=1)
        texels = net.unet(x)[0].permute(1, 2, 0).reshape(s * s, -1)
        vertex_features = (texels[inputs["sample_texels"]] * inputs["sample_weights"][..., None]).sum(1)
        observer_features = vertex_features[inputs["observers"]]
        points = inputs["points"].clone().requires_grad_(True)
        with torch.no_grad():
            indices = torch.cdist(points, inputs["observer_positions"]).topk(k, largest=False).indices
        offset = points[:, None, :] - inputs["observer_positions"][indices]
        distance = torch.sqrt((offset**2).sum(-1) + 1e-12)
        cosine = (offset * inputs["observer_normals"][indices]).sum(-1) / distance
        sdf = net.decoder(observer_features[indices], distance, cosine)
        (gradient,) = torch.autograd.grad(sdf.sum(), points, create_graph=True)
        ps, pp = counts.surface, counts.perturbed
        surface = sdf[:ps].abs().mean()
        normal = (gradient[:ps] - inputs["normals"]).norm(dim=-1).mean()
        eikonal = ((gradient[ps:].norm(dim=-1) - 1.0) ** 2).mean()
        off_surface = torch.exp(-50.0 * sdf[ps + pp :].abs()).mean()
        loss = surface + normal + eikonal + 0.1 * off_surface
        loss.backward()
        optimizer.step()
        return loss

    return step


def torch_inputs(config, context, window) -> dict:
    """The parameter-free inputs of the PyTorch step, from one sampled window."""
    model = config.model
    raster, weights, association = context.raster, context.body.lbs_weights, context.association
    heights, poses = window.heights[-model.history :], window.poses[: model.pose_frames]
    frame = posed_frame(context, poses[-1], jnp.zeros((context.body.num_vertices, 1)))
    points = jnp.concatenate([window.surface_points[0], window.perturbed_points[0], window.uniform_points[0]])
    arrays = {
        "height_uv": to_uv(raster, F.height_features(heights)),
        "pose_uv": to_uv(raster, F.pose_features(poses[-1], weights, association)),
        "derivative_uv": to_uv(raster, F.derivative_features(poses[:-1], poses[1:], weights, association)),
        "points": F.to_root_frame(points, frame.joint_frames),
        "normals": F.rotate_to_root_frame(window.surface_normals[0], frame.joint_frames),
        "observer_positions": frame.observers,
        "observer_normals": frame.observer_normals,
    }
    tensors = {}
    for name, value in arrays.items():
        value = torch.from_numpy(np.array(value, np.float32))
        if value.ndim == 3:  # (S,S,C) or (B,S,S,C) maps to NCHW
            value = value[None]
        tensors[name] = value.permute(0, 3, 1, 2).contiguous() if value.ndim == 4 else value
    tensors["sample_texels"] = torch.from_numpy(np.array(raster.sample_texels, np.int64))
    tensors["sample_weights"] = torch.from_numpy(np.array(raster.sample_weights, np.float32))
    tensors["observers"] = torch.from_numpy(np.array(context.observers, np.int64))
    tensors["resolution"] = model.uv_resolution
    return tensors


def timed_pair(first, second, steps: int) -> tuple[float, float]:
    """Median seconds per call of two step functions, after two warm-up calls each, timed
    alternately so that a slow spell of the machine falls on both."""
    for _ in range(2):
        first()
        second()
    times = ([], [])
    for _ in range(steps):
        for step, spent in zip((first, second), times):
            started = time.perf_counter()
            step()
            spent.append(time.perf_counter() - started)
    return float(np.median(times[0])), float(np.median(times[1]))


def matmul_peak_flops(size: int = 2048, repeats: int = 5) -> float:
    """This machine's f32 matmul rate (FLOP/s) through XLA, the best of a few runs."""
    a = jnp.ones((size, size), jnp.float32)
    product = jax.jit(lambda x: x @ x)
    product(a).block_until_ready()
    best = min(_seconds(lambda: product(a).block_until_ready()) for _ in range(repeats))
    return 2.0 * size**3 / best


def _seconds(fn) -> float:
    started = time.perf_counter()
    fn()
    return time.perf_counter() - started


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cache", required=True)
    parser.add_argument("--configs", nargs="+", default=list(DEFAULT_CONFIGS),
                        help="UV:surface,perturbed,uniform per configuration")
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--sequences", type=int, default=2)
    add_allocator_flag(parser)
    args = parser.parse_args()
    threads = os.cpu_count()
    torch.set_num_threads(threads)
    peak = matmul_peak_flops()
    cache = Cache(args.cache)
    results = []
    for spec in args.configs:
        uv, points = spec.split(":")
        counts = tuple(int(c) for c in points.split(","))
        config = get_config("paper", method="ours", uv_resolution=int(uv), stage1_points=counts)
        data = load_training_data(cache, config)
        stages = stand_in_caches(cache, config, args.sequences)
        device = jax.devices()[0]
        state, context, stage1 = jax.device_put((init_state(config, data.context), data.context, stages[1]), device)
        model, train = _bookkeeping_free(config)
        flops = _jitted_update.lower(state, stage1, context, model, train, 1).compile().cost_analysis()
        flops = flops[0] if isinstance(flops, list) else flops
        step = train_step(config, 1)
        carry = {"state": state}

        def jax_step():
            carry["state"], metrics = step(carry["state"], stage1, context)
            jax.block_until_ready(metrics["loss"])

        window = sample_window(jax.random.key(0), stage1, PointCounts(*counts))
        torch.manual_seed(0)
        net = TorchAutoAvatar(int(uv))
        optimizer = torch.optim.Adam(net.parameters(), lr=1e-4)
        torch_step = torch_step_fn(net, optimizer, torch_inputs(config, data.context, window),
                                   config.model.neighbours, PointCounts(*counts))
        jax_seconds, torch_seconds = timed_pair(jax_step, torch_step, args.steps)
        entry = {"uv_resolution": int(uv), "points": list(counts), "neighbours": config.model.neighbours,
                 "decoder_hidden": config.model.decoder_hidden, "vertices": int(data.context.body.num_vertices),
                 "observers": int(data.context.observers.shape[0]),
                 "jax_seconds_per_step": round(jax_seconds, 3), "torch_seconds_per_step": round(torch_seconds, 3),
                 "speedup_over_torch": round(torch_seconds / jax_seconds, 2),
                 "jax_step_gflop": round(float(flops["flops"]) / 1e9, 2),
                 "jax_fraction_of_matmul_peak": round(float(flops["flops"]) / jax_seconds / peak, 3)}
        print(json.dumps(entry), flush=True)
        results.append(entry)
    print(json.dumps({"device": str(jax.devices()[0]), "cpu": platform.processor() or platform.machine(),
                      "threads": threads, "host_allocator": HOST_ALLOCATOR, "jax": jax.__version__,
                      "torch": torch.__version__,
                      "matmul_peak_gflops": round(peak / 1e9, 1), "results": results}, indent=1))


if __name__ == "__main__":
    main()
