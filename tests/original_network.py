"""An independent float64 numpy forward of the original AutoAvatar network, written from its
architecture (NCHW, OIHW kernels, untied biases (1,C,H,W), weight_g / weight_v linear layers),
reading the tensors by the original's key names: the reference the official mapping is held
to. Nothing here imports the project's model code."""

from __future__ import annotations

import numpy as np

LEAKY = 0.2
UNET_DOWN = (64, 128, 256, 256, 256)
UNET_UP = (256, 256, 128, 64)


def block_shapes(prefix: str, c_in: int, c_out: int, size: int, kernel: int = 3, kind: str = "plain") -> dict:
    """The tensors of one conv block: plain / down (conv2 and skip stride 2) / up (x2 first)."""
    mid = c_out if kind == "up" else c_in
    size2 = size // 2 if kind == "down" else size
    return {
        f"{prefix}.conv1.weight": (mid, c_in, kernel, kernel), f"{prefix}.conv1.bias": (1, mid, size, size),
        f"{prefix}.conv2.weight": (c_out, mid, kernel, kernel), f"{prefix}.conv2.bias": (1, c_out, size2, size2),
        f"{prefix}.conv_skip.weight": (c_out, c_in, 1, 1),
    }


def state_dict_shapes(size: int = 256, history: int = 3) -> dict:
    """key -> shape of the original DynNet's 70 network tensors at UV size x size."""
    # torch's order: a weight-normed layer keeps its bias first and appends weight_g, weight_v.
    shapes = {
        "shape_enc_dec.sdf_mlp.mlp.0.bias": (128,), "shape_enc_dec.sdf_mlp.mlp.0.weight_g": (128, 1),
        "shape_enc_dec.sdf_mlp.mlp.0.weight_v": (128, 128),
        "shape_enc_dec.sdf_mlp.mlp.1.weight": (1, 128), "shape_enc_dec.sdf_mlp.mlp.1.bias": (1,),
        "shape_enc_dec.pts_mlp.mlp.0.bias": (128,), "shape_enc_dec.pts_mlp.mlp.0.weight_g": (128, 1),
        "shape_enc_dec.pts_mlp.mlp.0.weight_v": (128, 82),
        "shape_enc_dec.pts_mlp.mlp.1.bias": (128,), "shape_enc_dec.pts_mlp.mlp.1.weight_g": (128, 1),
        "shape_enc_dec.pts_mlp.mlp.1.weight_v": (128, 128),
        "shape_enc_dec.weights_fc.weight": (1, 128), "shape_enc_dec.weights_fc.bias": (1,),
    }
    shapes.update(block_shapes("dynamics_net.local_pose_conv_block", 92, 32, size, kernel=1))
    shapes.update(block_shapes("dynamics_net.local_pose_vel_conv_block", 98, 32, size, kernel=1))
    shapes.update(block_shapes("dynamics_net.unet.conv_in", history + 32 * (history + 1), 64, size))
    resolution = size
    for i in range(4):
        shapes.update(block_shapes(f"dynamics_net.unet.conv_down{i}", UNET_DOWN[i], UNET_DOWN[i + 1], resolution,
                                   kind="down"))
        resolution //= 2
    c_in = UNET_DOWN[-1]
    for i, c_out in zip((3, 2, 1, 0), UNET_UP):
        resolution *= 2
        shapes.update(block_shapes(f"dynamics_net.unet.conv_up{i}", c_in, c_out, resolution, kind="up"))
        c_in = c_out
    shapes["dynamics_net.unet.conv_out.0.weight"] = (64, 64, 1, 1)
    shapes["dynamics_net.unet.conv_out.0.bias"] = (64,)
    return shapes


def random_state_dict(seed: int, size: int, history: int = 3) -> dict:
    """Random tensors of the original's shapes, scaled so activations stay of order one."""
    rng = np.random.default_rng(seed)
    state = {}
    for key, shape in state_dict_shapes(size, history).items():
        if key.endswith("weight_g"):
            value = rng.uniform(0.5, 1.5, shape)
        elif len(shape) == 4 and key.endswith(".bias"):
            value = 0.1 * rng.standard_normal(shape)
        elif len(shape) >= 2:
            value = rng.standard_normal(shape) / np.sqrt(np.prod(shape[1:]))
        else:
            value = 0.1 * rng.standard_normal(shape)
        state[key] = value.astype(np.float32)
    return state


def conv(x, weight, stride: int = 1, padding: int = 0):
    """NCHW convolution, zero padding, OIHW weight, no bias."""
    x = np.pad(x, ((0, 0), (0, 0), (padding, padding), (padding, padding)))
    kh, kw = weight.shape[2:]
    h = (x.shape[2] - kh) // stride + 1
    w = (x.shape[3] - kw) // stride + 1
    out = np.zeros((x.shape[0], weight.shape[0], h, w))
    for u in range(kh):
        for v in range(kw):
            window = x[:, :, u : u + stride * (h - 1) + 1 : stride, v : v + stride * (w - 1) + 1 : stride]
            out += np.einsum("oc,bchw->bohw", weight[:, :, u, v], window)
    return out


def upsample_bilinear2x(x):
    """torch's F.interpolate(scale_factor=2, mode='bilinear', align_corners=False)."""

    def axis_weights(n):
        source = np.maximum((np.arange(2 * n) + 0.5) / 2.0 - 0.5, 0.0)
        low = np.floor(source).astype(int)
        high = np.minimum(low + 1, n - 1)
        frac = source - low
        matrix = np.zeros((2 * n, n))
        matrix[np.arange(2 * n), low] += 1.0 - frac
        matrix[np.arange(2 * n), high] += frac
        return matrix

    rows, cols = axis_weights(x.shape[2]), axis_weights(x.shape[3])
    return np.einsum("ih,bchw,jw->bcij", rows, x, cols)


def leaky(x):
    return np.where(x > 0, x, LEAKY * x)


def block(state: dict, prefix: str, x, kind: str = "plain"):
    """One conv block: lrelu(conv2(lrelu(conv1(x)))) + skip(x), as the original composes it."""
    f64 = {k: np.asarray(v, np.float64) for k, v in state.items() if k.startswith(prefix + ".")}
    kernel = f64[f"{prefix}.conv1.weight"].shape[-1]
    if kind == "up":
        x = upsample_bilinear2x(x)
    stride = 2 if kind == "down" else 1
    skip = conv(x, f64[f"{prefix}.conv_skip.weight"], stride=stride)
    h = leaky(conv(x, f64[f"{prefix}.conv1.weight"], padding=kernel // 2) + f64[f"{prefix}.conv1.bias"])
    h = leaky(conv(h, f64[f"{prefix}.conv2.weight"], stride=stride, padding=kernel // 2) + f64[f"{prefix}.conv2.bias"])
    return h + skip


def unet(state: dict, x):
    """(B, 131, S, S) in the original's channel order -> (B, 64, S, S) after the tanh."""
    p = "dynamics_net.unet"
    x = block(state, f"{p}.conv_in", x)
    x0 = block(state, f"{p}.conv_down0", x, "down")
    x1 = block(state, f"{p}.conv_down1", x0, "down")
    x2 = block(state, f"{p}.conv_down2", x1, "down")
    x3 = block(state, f"{p}.conv_down3", x2, "down")
    y = block(state, f"{p}.conv_up3", x3, "up") + x2
    y = block(state, f"{p}.conv_up2", y, "up") + x1
    y = block(state, f"{p}.conv_up1", y, "up") + x0
    y = block(state, f"{p}.conv_up0", y, "up") + x
    weight = np.asarray(state[f"{p}.conv_out.0.weight"], np.float64)
    bias = np.asarray(state[f"{p}.conv_out.0.bias"], np.float64)
    return np.tanh(conv(y, weight) + bias[None, :, None, None])


def softplus(x, beta: float = 100.0, threshold: float = 20.0):
    return np.where(beta * x > threshold, x, np.log1p(np.exp(np.minimum(beta * x, threshold))) / beta)


def _linear(state: dict, prefix: str, x):
    bias = np.asarray(state[f"{prefix}.bias"], np.float64)
    if f"{prefix}.weight_v" in state:
        v = np.asarray(state[f"{prefix}.weight_v"], np.float64)
        g = np.asarray(state[f"{prefix}.weight_g"], np.float64)
        weight = g * v / np.linalg.norm(v, axis=1, keepdims=True)
    else:
        weight = np.asarray(state[f"{prefix}.weight"], np.float64)
    return x @ weight.T + bias


def embed(x, frequencies: int = 4):
    """The raw values, then per frequency 2^i the sines of all channels, then their cosines."""
    parts = [x]
    for i in range(frequencies):
        parts += [np.sin(x * 2.0**i), np.cos(x * 2.0**i)]
    return np.concatenate(parts, axis=-1)


def decoder(state: dict, geometry, features):
    """geometry (M,K,2) of (cosine, distance), features (M,K,64) -> SDF (M,)."""
    p = "shape_enc_dec"
    x = np.concatenate([embed(np.asarray(geometry, np.float64)), np.asarray(features, np.float64)], axis=-1)
    x = softplus(_linear(state, f"{p}.pts_mlp.mlp.0", x))
    x = softplus(_linear(state, f"{p}.pts_mlp.mlp.1", x))
    logits = _linear(state, f"{p}.weights_fc", x)
    weights = np.exp(logits - logits.max(axis=1, keepdims=True))
    weights /= weights.sum(axis=1, keepdims=True)
    pooled = (weights * x).sum(axis=1)
    return _linear(state, f"{p}.sdf_mlp.mlp.1", softplus(_linear(state, f"{p}.sdf_mlp.mlp.0", pooled)))[:, 0]
