"""Bumpy terrain: multi-octave Perlin noise sampled on a grid (pure numpy, no MuJoCo).

The grid is laid out exactly as a MuJoCo heightfield: row i lies at y = -w/2 + i*cell,
column j at x = -w/2 + j*cell, and each cell is split into two triangles along the
diagonal from its (low x, low y) corner to its (high x, high y) corner. `height_at`
interpolates on those triangles, so it agrees with what MuJoCo collides and ray-casts.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from pyfastnoiselite.pyfastnoiselite import FastNoiseLite, FractalType, NoiseType

from goalcycle_suite import dimensions

NOISE_OCTAVES = 3
NOISE_LACUNARITY = 2.0
NOISE_GAIN = 0.5


@dataclasses.dataclass(frozen=True, eq=False)
class Terrain:
    """Terrain heights over the square [-w/2, w/2]^2; `heights is None` means flat (z = 0)."""

    world_size: float
    heights: np.ndarray | None
    cell: float

    @property
    def flat(self) -> bool:
        return self.heights is None

    @property
    def origin(self) -> float:
        return -self.world_size / 2.0

    @property
    def min_height(self) -> float:
        return 0.0 if self.heights is None else float(self.heights.min())

    @property
    def max_height(self) -> float:
        return 0.0 if self.heights is None else float(self.heights.max())

    def height_at(self, x, y) -> np.ndarray:
        """Surface height at world (x, y), on MuJoCo's triangulation; 0 when flat."""
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        if self.heights is None:
            return np.zeros(np.broadcast(x, y).shape)
        h = self.heights
        n = h.shape[0] - 1
        u = np.clip((x - self.origin) / self.cell, 0.0, n)
        v = np.clip((y - self.origin) / self.cell, 0.0, n)
        col = np.minimum(np.floor(u).astype(int), n - 1)
        row = np.minimum(np.floor(v).astype(int), n - 1)
        fu, fv = u - col, v - row
        h00 = h[row, col]
        h10 = h[row, col + 1]      # +x neighbour
        h01 = h[row + 1, col]      # +y neighbour
        h11 = h[row + 1, col + 1]
        lower = h00 + fu * (h10 - h00) + fv * (h11 - h10)
        upper = h00 + fv * (h01 - h00) + fu * (h11 - h01)
        return np.where(fu >= fv, lower, upper)

    def slope_deg_at(self, x, y) -> np.ndarray:
        """Steepest slope of the surface at (x, y) in degrees (central differences)."""
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        if self.heights is None:
            return np.zeros(np.broadcast(x, y).shape)
        e = self.cell / 2.0
        dzdx = (self.height_at(x + e, y) - self.height_at(x - e, y)) / (2 * e)
        dzdy = (self.height_at(x, y + e) - self.height_at(x, y - e)) / (2 * e)
        return np.degrees(np.arctan(np.hypot(dzdx, dzdy)))

    def max_slope_deg_over(self, x, y, radius: float) -> float:
        """Steepest slope at the centre and eight points on a circle of `radius`."""
        angles = np.linspace(0.0, 2 * np.pi, 8, endpoint=False)
        xs = np.concatenate([[x], x + radius * np.cos(angles)])
        ys = np.concatenate([[y], y + radius * np.sin(angles)])
        return float(self.slope_deg_at(xs, ys).max())


def generate_terrain(world_size: float, amplitude: float, frequency: float,
                     seed: int, cell: float = dimensions.TERRAIN_CELL) -> Terrain:
    """Perlin fBm terrain: height = amplitude * noise(frequency * x, frequency * y).

    `frequency` is that of the lowest octave (per metre); each further octave doubles
    it and halves its weight, and the fBm sum is normalised to [-1, 1] (libnoise's
    convention for "amplitude"). Amplitude or frequency 0 gives a flat terrain.
    """
    if amplitude == 0.0 or frequency == 0.0:
        return Terrain(world_size=world_size, heights=None, cell=cell)
    samples = int(round(world_size / cell)) + 1
    cell = world_size / (samples - 1)
    noise = FastNoiseLite(int(seed) % (2**31 - 1))
    noise.noise_type = NoiseType.NoiseType_Perlin
    noise.fractal_type = FractalType.FractalType_FBm
    noise.fractal_octaves = NOISE_OCTAVES
    noise.fractal_lacunarity = NOISE_LACUNARITY
    noise.fractal_gain = NOISE_GAIN
    noise.frequency = float(frequency)
    axis = -world_size / 2.0 + cell * np.arange(samples)
    xs, ys = np.meshgrid(axis, axis)  # rows follow y, columns follow x
    coords = np.stack([xs.ravel(), ys.ravel()]).astype(np.float32)
    values = np.asarray(noise.gen_from_coords(coords), dtype=float).reshape(samples, samples)
    heights = amplitude * np.clip(values, -1.0, 1.0)
    heights.setflags(write=False)
    return Terrain(world_size=world_size, heights=heights, cell=cell)
