"""Robust regression with T-MEE in one screen (the robustness of the paper's Propositions 2–3).

A linear policy ``actions = features @ W`` is fitted to 7-D targets corrupted by heavy-tailed noise (clipped Cauchy
and impulse, as in the paper's noisy-action regime) with MSE alone and with MSE + α·T-MEE after an MSE warm-up.
T-MEE's kernel gives outliers an exponentially small pull, so the fit stays close to the clean weights.

    python examples/robust_regression.py
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mee_jax import Objective, renyi_entropy


def make_data(seed: int, num_samples: int, num_features: int, action_dim: int, noise: str):
    """Features (N, F), noisy targets (N, D) and the clean weights (F, D)."""
    rng = np.random.default_rng(seed)
    features = rng.normal(size=(num_samples, num_features)).astype(np.float32)
    weights = rng.normal(size=(num_features, action_dim)).astype(np.float32) * 0.3
    clean = features @ weights
    gaussian = rng.normal(size=clean.shape) * 0.02
    if noise == "cauchy":  # clipped to ±2, as the paper truncates Cauchy action noise to the action bounds
        corruption = np.clip(0.05 * rng.standard_cauchy(size=clean.shape), -2.0, 2.0)
    else:  # impulse: 10% of the targets get a large zero-mean kick
        kicked = rng.random(clean.shape) < 0.1
        corruption = kicked * rng.choice([-1.0, 1.0], size=clean.shape) * rng.uniform(2, 6, size=clean.shape)
    return features, (clean + gaussian + corruption).astype(np.float32), weights


def fit(features, targets, objective: Objective, steps: int, learning_rate: float):
    """Adam on the objective; returns the fitted weights (F, D)."""
    weights = jnp.zeros((features.shape[1], targets.shape[1]))
    optimizer = optax.adam(learning_rate)

    @jax.jit
    def update(weights, opt_state, step):
        def loss(w):
            errors = (features @ w - targets)[:, None, :]  # (N, K=1, D)
            return objective(errors, None, step=step, total_steps=steps)[0]

        grads = jax.grad(loss)(weights)
        updates, opt_state = optimizer.update(grads, opt_state)
        return optax.apply_updates(weights, updates), opt_state

    opt_state = optimizer.init(weights)
    for step in range(steps):
        weights, opt_state = update(weights, opt_state, step)
    return weights


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--samples", type=int, default=1000)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--alpha", type=float, default=1.0)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    print(f"{'noise':<8} {'objective':<22} {'‖W − W*‖ / ‖W*‖':>16} {'H₂ of clean-target errors':>27}")
    for noise in ("cauchy", "impulse"):
        features, targets, true_weights = make_data(args.seed, args.samples, 10, 7, noise)
        for label, objective in (
            ("MSE", Objective(loss="mse")),
            (f"MSE + {args.alpha:g}·T-MEE", Objective(loss="tmee", alpha=args.alpha, sigma=0.5)),
        ):
            weights = fit(features, targets, objective, args.steps, learning_rate=0.02)
            relative_error = float(jnp.linalg.norm(weights - true_weights) / np.linalg.norm(true_weights))
            entropy = float(renyi_entropy(features @ (weights - true_weights), sigma=0.05))
            print(f"{noise:<8} {label:<22} {relative_error:>16.4f} {entropy:>27.2f}")


if __name__ == "__main__":
    main()
