"""Periodic band-limited textures of the tabletop bodies (room, wood table, boxes, gripper)."""

from __future__ import annotations

import numpy as np

TEX_SIZE = 512  # texels per texture side (power of 2)


def band_noise(
    rng: np.random.Generator, channels: int, min_wl: float, max_wl: float, stretch: float = 1.0
) -> np.ndarray:
    """Periodic band-limited 1/f noise (TEX_SIZE^2 x channels, unit std); wavelengths in texels.

    stretch > 1 elongates the features along x (wood grain).
    """
    n = TEX_SIZE
    white = rng.standard_normal((channels, n, n))
    fy = np.fft.fftfreq(n)[:, None]
    fx = np.fft.rfftfreq(n)[None, :] * stretch
    f = np.sqrt(fx * fx + fy * fy)
    f[0, 0] = 1.0
    gain = np.exp(-((f * min_wl) ** 4)) * (1.0 - np.exp(-((f * max_wl) ** 2))) / f  # sharp high cut
    gain[0, 0] = 0.0
    noise = np.fft.irfft2(np.fft.rfft2(white) * gain, s=(n, n))
    noise /= noise.std(axis=(1, 2), keepdims=True)
    return np.moveaxis(noise, 0, -1)


def make_texture(
    rng: np.random.Generator,
    base: tuple[float, float, float],
    contrast: float,
    texel: float,
    min_wl: float,
    max_wl: float,
) -> np.ndarray:
    """RGB texture: base colour modulated by luminance noise plus faint chroma noise (wavelengths in m)."""
    lum = band_noise(rng, 1, min_wl / texel, max_wl / texel)
    chroma = band_noise(rng, 3, 2 * min_wl / texel, max_wl / texel)
    tex = np.asarray(base) * (1.0 + contrast * lum) + 0.02 * chroma
    return np.clip(tex, 0.0, 1.0).astype(np.float32)


def make_wood_texture(
    rng: np.random.Generator,
    base: tuple[float, float, float],
    texel: float,
    min_wl: float,
    groove: float,
    plank: int = 64,
) -> np.ndarray:
    """Table texture: planks along x with soft grooves, wood grain and isotropic noise."""
    grain = band_noise(rng, 1, min_wl / texel, 0.6 / texel, stretch=4.0)
    fine = band_noise(rng, 1, min_wl / texel, 0.12 / texel)
    y = np.arange(TEX_SIZE)[:, None, None] * texel
    period = plank * texel
    to_groove = np.abs((y + period / 2) % period - period / 2)  # metres to the nearest plank edge
    lum = (1.0 + 0.22 * grain + 0.12 * fine) * (1.0 - 0.25 * np.exp(-((to_groove / groove) ** 2)))
    tex = np.asarray(base) * lum + 0.015 * band_noise(rng, 3, 2 * min_wl / texel, 0.6 / texel)
    return np.clip(tex, 0.0, 1.0).astype(np.float32)
