"""The IGR objective of the paper (Sec. 3.3): L = L_s + L_n + 1.0 L_igr + 0.1 L_o."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp


@dataclasses.dataclass(frozen=True)
class LossWeights:
    """lambda_igr = 1.0, lambda_o = 0.1 and gamma = 50 as in the paper."""

    surface: float = 1.0
    normal: float = 1.0
    eikonal: float = 1.0
    off_surface: float = 0.1
    gamma: float = 50.0


def sdf_and_gradient(sdf_fn, points):
    """points (P,3) -> sdf (P,) and its spatial gradient (P,3). Each value depends on its own
    point only, so the gradient of the sum is the per-point gradient."""
    values, pullback = jax.vjp(sdf_fn, points)
    (gradient,) = pullback(jnp.ones_like(values))
    return values, gradient


def igr_loss(sdf_and_gradient_fn, surface_points, surface_normals, perturbed_points, uniform_points,
             weights: LossWeights = LossWeights()):
    """The paper's loss for one frame; returns (total, {term: value}).

    sdf_and_gradient_fn: points (P,3) -> (sdf (P,), spatial gradient (P,3)), e.g.
    `Avatar.sdf_and_gradient` of a frame, or `sdf_and_gradient` of any SDF by autodiff.

    surface_points, surface_normals (Ps,3) sampled on the scan; perturbed_points (Pp,3) near it;
    uniform_points (Pu,3) in the box. L_s and L_n on the surface points, the Eikonal term on
    the perturbed and uniform points, L_o on the uniform points alone.
    """
    points = jnp.concatenate([surface_points, perturbed_points, uniform_points], axis=0)
    values, gradient = sdf_and_gradient_fn(points)
    ps, pp = surface_points.shape[0], perturbed_points.shape[0]
    on_surface = values[:ps]
    surface = jnp.mean(jnp.abs(on_surface))
    normal = jnp.mean(jnp.linalg.norm(gradient[:ps] - surface_normals, axis=-1))
    eikonal = jnp.mean((jnp.linalg.norm(gradient[ps:], axis=-1) - 1.0) ** 2)
    off_surface = jnp.mean(jnp.exp(-weights.gamma * jnp.abs(values[ps + pp :])))
    total = (
        weights.surface * surface + weights.normal * normal
        + weights.eikonal * eikonal + weights.off_surface * off_surface
    )
    return total, {"surface": surface, "normal": normal, "eikonal": eikonal, "off_surface": off_surface}
