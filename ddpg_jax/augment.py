"""Random shifts of pixel observations at update time (`Config.pixel_shift`).

DrQ (Kostrikov, Yarats & Fergus 2020, "Image Augmentation Is All You Need", §3.1): each image of a
sampled minibatch is padded by p pixels on every side, repeating its border pixels, and cropped back
to H×W at an offset (dy, dx) drawn uniformly from {0, …, 2p}²; the critic's target and both losses
see the shifted images. Here obs and next_obs of each transition get independent offsets, as in
DrQ-v2 (Yarats et al. 2021). The replay keeps the frames as rendered; only the minibatch moves.

Observations are flat, as the loop carries them: obs [B, H·W·C] uint8, the image (H, W, C)
row-major (`envs.pixels`, `Config.image_shape`). The shift keeps shape and dtype, and an offset of
(p, p) is the identity.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from ddpg_jax.types import Transition

SHIFT_STREAM = 0x5348  # fold_in constant naming the shifts' key stream ("SH")


def shift_images(images: jax.Array, offsets: jax.Array, pad: int) -> jax.Array:
    """images [B, H, W, C] padded by `pad` (border pixels repeated), cropped back to H×W at
    offsets [B, 2] (rows, columns) in {0, …, 2·pad}: out[b, i, j] = images[b, clip(i + dy − p),
    clip(j + dx − p)], clip to [0, H−1] and [0, W−1]."""
    _, h, w, c = images.shape
    padded = jnp.pad(images, ((0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")
    crop = lambda image, o: jax.lax.dynamic_slice(image, (o[0], o[1], 0), (h, w, c))  # noqa: E731
    return jax.vmap(crop)(padded, offsets)


def random_shift(obs: jax.Array, key: jax.Array, image_shape: tuple[int, int, int], pad: int) -> jax.Array:
    """obs [B, H·W·C] with each image shifted by its own offset drawn from {0, …, 2·pad}² (`key`)."""
    batch = obs.shape[0]
    offsets = jax.random.randint(key, (batch, 2), 0, 2 * pad + 1)
    images = obs.reshape(batch, *image_shape)
    return shift_images(images, offsets, pad).reshape(obs.shape)


def shifted(
    sample: Callable[[jax.Array], Transition], image_shape: tuple[int, int, int], pad: int
) -> Callable[[jax.Array], Transition]:
    """`sample(key) -> Transition [B]` wrapped so that its obs and next_obs come shifted (DrQ). The
    sample keeps its key, so a run draws the same minibatches with and without the shift; the
    offsets come from a stream of their own (`SHIFT_STREAM`), split for obs and next_obs."""

    def sample_shifted(key: jax.Array) -> Transition:
        obs_key, next_key = jax.random.split(jax.random.fold_in(key, SHIFT_STREAM))
        batch = sample(key)
        return batch._replace(
            obs=random_shift(batch.obs, obs_key, image_shape, pad),
            next_obs=random_shift(batch.next_obs, next_key, image_shape, pad),
        )

    return sample_shifted
