"""Terrain for training and evaluation: a height map (numpy, metres) that becomes a MuJoCo hfield.

The training map is a grid of 8 m tiles: rows are difficulty levels (row 0 is flat ground for
every column), columns are terrain types in HIMLoco's proportions (smooth slope, rough slope,
stairs up, stairs down, discrete obstacles). The same array answers height queries for the
privileged critic observation and the rewards, so no ray casting is needed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

TILE = 8.0          # m, one curriculum tile
# m of flat ground around the map: wider than a 20 s walk at 1 m/s from an edge tile's centre
# takes a robot beyond its tile (the height field is the only ground; past it a robot falls)
BORDER = 18.0
RES = 0.1           # m per height sample (hfield collisions cost ~4x more at 0.05)
PLATFORM = 2.0      # m, flat square at the centre of sloped and stair tiles
STEP_WIDTH = 0.30   # m, a stair tile's tread unless the terrain draws one per tile

# column types, HIMLoco's proportions over 10 columns ("rough": flat ground with noise)
KINDS = ("flat", "slope", "rough_slope", "rough", "stairs_up", "stairs_down", "discrete")
TYPES_10 = ["slope", "rough_slope", "rough_slope", "stairs_up", "stairs_up", "stairs_up",
            "stairs_down", "stairs_down", "stairs_down", "discrete"]


@dataclass
class HeightMap:
    """heights[iy, ix] at world (x0 + ix * res, y0 + iy * res)."""

    heights: np.ndarray
    x0: float
    y0: float
    res: float

    @property
    def size_x(self) -> float:
        return (self.heights.shape[1] - 1) * self.res

    @property
    def size_y(self) -> float:
        return (self.heights.shape[0] - 1) * self.res

    def height_at(self, x, y) -> np.ndarray:
        """Bilinear terrain height at world points (any shape); clamped at the map's edge."""
        h = self.heights
        fx = np.clip((np.asarray(x) - self.x0) / self.res, 0.0, h.shape[1] - 1.001)
        fy = np.clip((np.asarray(y) - self.y0) / self.res, 0.0, h.shape[0] - 1.001)
        ix = fx.astype(np.int64)
        iy = fy.astype(np.int64)
        tx = fx - ix
        ty = fy - iy
        h00 = h[iy, ix]
        h01 = h[iy, ix + 1]
        h10 = h[iy + 1, ix]
        h11 = h[iy + 1, ix + 1]
        return (h00 * (1 - tx) + h01 * tx) * (1 - ty) + (h10 * (1 - tx) + h11 * tx) * ty


def _tile_coords(n: int):
    c = (np.arange(n) + 0.5) * RES - TILE / 2.0  # sample centres relative to the tile centre
    return np.meshgrid(c, c, indexing="xy")


def pyramid_slope(slope: float, n: int) -> np.ndarray:
    """Centre platform at height slope * (distance to border); positive slope = a hill."""
    xx, yy = _tile_coords(n)
    r = np.maximum(np.abs(xx), np.abs(yy))
    d = np.clip(TILE / 2.0 - r, 0.0, TILE / 2.0 - PLATFORM / 2.0)
    return slope * d


def stair_count(tread: float) -> int:
    """Whole treads between a stair tile's border and its platform (a tread that does not divide
    that run widens the platform's step)."""
    return int(np.floor((TILE / 2.0 - PLATFORM / 2.0) / tread + 1e-9))


def pyramid_stairs(step: float, n: int, tread: float = STEP_WIDTH) -> np.ndarray:
    """Concentric steps rising (step > 0) or falling (step < 0) towards a centre platform."""
    xx, yy = _tile_coords(n)
    r = np.maximum(np.abs(xx), np.abs(yy))
    d = np.clip(TILE / 2.0 - r, 0.0, TILE / 2.0 - PLATFORM / 2.0)
    return step * np.floor(d / tread + 1e-9)   # at most stair_count(tread): d stops at the platform


def rough(amplitude: float, n: int, rng) -> np.ndarray:
    """Uniform noise on a 0.1 m grid, bilinearly refined to the sample resolution."""
    if amplitude <= 0.0:
        return np.zeros((n, n))
    m = n // 2 + 2
    coarse = rng.uniform(-amplitude, amplitude, (m, m))
    idx = np.arange(n) / 2.0
    i0 = idx.astype(int)
    t = idx - i0
    rows = coarse[i0] * (1 - t)[:, None] + coarse[i0 + 1] * t[:, None]
    return rows[:, i0] * (1 - t)[None, :] + rows[:, i0 + 1] * t[None, :]


def discrete(height: float, n: int, rng, count: int = 40) -> np.ndarray:
    h = np.zeros((n, n))
    if height <= 0.0:
        return h
    for _ in range(count):
        w = rng.integers(int(0.4 / RES), int(1.2 / RES) + 1, 2)
        ix, iy = rng.integers(0, n - w.max(), 2)
        h[iy:iy + w[1], ix:ix + w[0]] = rng.uniform(-height, height)
    c = n // 2
    p = int(PLATFORM / 2 / RES)
    h[c - p:c + p, c - p:c + p] = 0.0
    return h


@dataclass(frozen=True)
class Scale:
    """What a curriculum level means: each pair is (level 1, top level), linear in between; level
    0 is flat ground. Slopes are linear in their rise per metre (tan), given in degrees."""

    step_m: tuple = (0.2 / 9, 0.20)
    slope_deg: tuple = (float(np.degrees(np.arctan(0.6 / 9))), float(np.degrees(np.arctan(0.6))))
    rough_m: tuple = (0.05 / 9, 0.05)

    @staticmethod
    def legacy(levels: int) -> "Scale":
        """runs himha1-4: 0.20 m x d steps, 0.6 x d rise (31 degrees at the top), 0.05 x d noise,
        d = level / top level."""
        top = max(levels - 1, 1)
        return Scale((0.2 / top, 0.2), tuple(float(np.degrees(np.arctan(0.6 * f))) for f in (1 / top, 1.0)),
                     (0.05 / top, 0.05))

    def at(self, level: int, levels: int) -> dict:
        """step (m), slope (rise per metre) and noise amplitude (m) of a level."""
        if level <= 0:
            return {"step": 0.0, "slope": 0.0, "rough": 0.0}
        f = (level - 1) / max(levels - 2, 1)
        lerp = lambda ab: ab[0] + f * (ab[1] - ab[0])  # noqa: E731
        t0, t1 = np.tan(np.radians(self.slope_deg))
        return {"step": lerp(self.step_m), "slope": float(t0 + f * (t1 - t0)), "rough": lerp(self.rough_m)}


def legacy_values(difficulty: float) -> dict:
    """A tile's step, slope and noise at difficulty in [0, 1] on the legacy scale (runs himha1-4)."""
    d = float(difficulty)
    return {"step": 0.20 * d, "slope": 0.6 * d, "rough": 0.05 * d}


def tile(kind: str, difficulty: float, n: int, rng, values: dict | None = None) -> np.ndarray:
    """One tile at difficulty in [0, 1]; difficulty 0 is flat ground for every kind. values (from
    Scale.at) gives the step, slope and noise, and may give a stair tread ("tread", m); without
    it, the legacy scale of difficulty."""
    d = float(difficulty)
    v = values or legacy_values(d)
    tread = v.get("tread", STEP_WIDTH)
    slope, step = v["slope"], v["step"]
    if kind == "slope":
        return pyramid_slope(slope if rng.random() < 0.5 else -slope, n)
    if kind == "rough_slope":
        return pyramid_slope(slope if rng.random() < 0.5 else -slope, n) + rough(v["rough"], n, rng)
    if kind == "rough":
        return rough(v["rough"], n, rng)
    if kind == "stairs_up":
        return pyramid_stairs(-step, n, tread)   # the robot starts on the low centre and climbs out
    if kind == "stairs_down":
        return pyramid_stairs(step, n, tread)    # the robot starts on the high centre and descends
    if kind == "discrete":
        return discrete(0.05 + 0.15 * d if d > 0 else 0.0, n, rng)
    if kind == "flat":
        return np.zeros((n, n))
    raise ValueError(f"unknown terrain kind {kind!r}")


def stair_boxes(step: float, cx: float, cy: float, base: float = 0.0, tread: float = STEP_WIDTH) -> np.ndarray:
    """Solid boxes for one pyramid-stairs tile centred at (cx, cy), rows (x, y, z, half x, half y,
    half z): the same treads as pyramid_stairs, with vertical risers. step > 0 rises towards the
    centre (stairs down from the platform): stacked squares, one step thick each. step < 0 falls
    towards it (a pit, stairs up out of it): square rings, each from the pit's floor to its tread.
    base is the tile's height at its border."""
    n_steps = stair_count(tread)
    rows = []
    if step > 0:
        for j in range(1, n_steps + 1):
            a = TILE / 2.0 - tread * j
            rows.append((cx, cy, base + step * (j - 0.5), a, a, step / 2.0))
    elif step < 0:
        floor = base + step * n_steps
        for j in range(n_steps):
            a = TILE / 2.0 - tread * j
            b = a - tread
            top = base + step * j
            hz = (top - floor) / 2.0
            z = floor + hz
            m = (a + b) / 2.0
            rows += [(cx, cy + m, z, a, tread / 2.0, hz), (cx, cy - m, z, a, tread / 2.0, hz),
                     (cx + m, cy, z, tread / 2.0, b, hz), (cx - m, cy, z, tread / 2.0, b, hz)]
    return np.array(rows, dtype=float).reshape(-1, 6)


@dataclass
class TrainingTerrain:
    hmap: HeightMap
    levels: int
    columns: list[str]
    # with stair risers: the ground MuJoCo collides with (the height field under the stair boxes
    # lowered to each tile's lowest tread) and the boxes; hmap keeps answering height queries
    collision: HeightMap | None = None
    boxes: np.ndarray | None = None
    # tread of each stair tile [level, column], m (0 for other kinds)
    treads: np.ndarray | None = None

    def tile_centre(self, level, col):
        """World (x, y) of the centre of tile (level, col); arrays allowed."""
        return (np.asarray(level) * TILE + TILE / 2.0, np.asarray(col) * TILE + TILE / 2.0)


def training_terrain(levels: int = 10, columns: list[str] | None = None, seed: int = 0,
                     flat: bool = False, scale: Scale | None = None, border: float = BORDER,
                     risers: bool = False, treads: tuple | None = None) -> TrainingTerrain:
    """levels x len(columns) tiles of TILE m, x = level direction, y = column direction, with a
    flat border. Row (level) 0 is flat. flat=True gives one flat map of the same size. scale says
    what a level means (default: the legacy one); border the flat ground around the tiles (m).
    risers: the stair tiles collide as boxes with vertical risers (stair_boxes) instead of the
    height field, whose 0.1 m samples make every riser a ramp. treads (lowest, highest), m: each
    stair tile's tread drawn uniformly between them (from its own generator, so the other tiles
    are the same as without); None: STEP_WIDTH everywhere."""
    columns = list(columns or TYPES_10)
    rng = np.random.default_rng(seed)
    tread_rng = np.random.default_rng([seed, 1])
    n = int(round(TILE / RES))
    nb = int(round(border / RES))
    ny = len(columns) * n + 2 * nb + 1
    nx = levels * n + 2 * nb + 1
    h = np.zeros((ny, nx))
    hc = h.copy() if risers and not flat else None   # the ground MuJoCo collides with
    boxes = []
    tile_treads = np.zeros((levels, len(columns)))
    if not flat:
        for lv in range(levels):
            d = lv / max(levels - 1, 1)
            level_values = legacy_values(d) if scale is None else scale.at(lv, levels)
            for ci, kind in enumerate(columns):
                stairs = kind in ("stairs_up", "stairs_down")
                tread = float(tread_rng.uniform(*treads)) if stairs and treads is not None else STEP_WIDTH
                values = {**level_values, "tread": tread}
                if stairs:
                    tile_treads[lv, ci] = tread
                block = (slice(nb + ci * n, nb + (ci + 1) * n), slice(nb + lv * n, nb + (lv + 1) * n))
                h[block] = tile(kind, d, n, rng, values)
                if hc is not None:
                    hc[block] = h[block]
                if hc is None or not stairs or values["step"] <= 0.0:
                    continue
                step = values["step"] if kind == "stairs_down" else -values["step"]
                boxes.append(stair_boxes(step, lv * TILE + TILE / 2.0, ci * TILE + TILE / 2.0, tread=tread))
                # under the boxes; the tile's outermost samples keep the border's height, so the
                # height field's drop to the floor lies under the outer ring, not beside it
                inner = (slice(block[0].start + 1, block[0].stop - 1), slice(block[1].start + 1, block[1].stop - 1))
                hc[inner] = h[block].min()
    hmap = HeightMap(h, x0=-border, y0=-border, res=RES)
    if hc is None:
        return TrainingTerrain(hmap, levels, columns, treads=tile_treads)
    collision = HeightMap(hc, x0=-border, y0=-border, res=RES)
    return TrainingTerrain(hmap, levels, columns, collision, np.concatenate(boxes) if boxes else None,
                           tile_treads)


# ----------------------------------------------------------------------------- evaluation tracks

def track(kind: str, levels: int = 10, level_len: float = 8.0, width: float = 4.0,
          lead_in: float = 3.0) -> tuple[HeightMap, float]:
    """The paper's Table I track along +x starting at x = 0 (after a flat lead-in).

    stairs: per level 4 m of steps up and 4 m down, step height 0.10 m + 0.01 m per level;
    slopes: per level 4 m up and 4 m down at 0.15 rad + 0.05 rad per level.
    Returns the height map and the x where the track begins.
    """
    nx = int(round((lead_in + levels * level_len + 4.0) / RES)) + 1
    ny = int(round(width / RES)) + 1
    x = np.arange(nx) * RES - lead_in
    h1 = np.zeros(nx)
    half = level_len / 2.0
    for lv in range(levels):
        xs = lv * level_len
        local = x - xs
        m_up = (local >= 0) & (local < half)
        m_dn = (local >= half) & (local < level_len)
        if kind == "stairs":
            sh = 0.10 + 0.01 * lv
            nsteps = int(half / 2 / STEP_WIDTH)     # climb for 2 m, platform, then descend
            up = np.minimum(np.floor(local / STEP_WIDTH) + 1, nsteps) * sh
            dn = np.minimum(np.floor((level_len - local) / STEP_WIDTH) + 1, nsteps) * sh
            h1[m_up] = up[m_up]
            h1[m_dn] = dn[m_dn]
        elif kind == "slopes":
            ang = 0.15 + 0.05 * lv
            t = np.tan(ang)
            peak = min(half * t, 1.5)   # cap the hill; steep levels get a plateau
            up = np.minimum(local * t, peak)
            dn = np.minimum((level_len - local) * t, peak)
            h1[m_up] = up[m_up]
            h1[m_dn] = dn[m_dn]
        else:
            raise ValueError(kind)
    h = np.repeat(h1[None, :], ny, axis=0)
    return HeightMap(h, x0=-lead_in, y0=-width / 2.0, res=RES), 0.0


# m across the probes' map, the robot starting in the middle: a gait that drifts in yaw on a
# zero yaw command (0.5 rad in 15 s on a slope) must not walk off its side, which a 4 m map let
# it do and the probe counted as a fall
FIG5_WIDTH_M = 12.0


SIM_LANE_M = 4.0         # `himha sim`'s terrain pieces are this wide (src/scene.rs LANE_WIDTH_M)
SIM_TREAD_M = 0.40       # its stairs' tread
SIM_STAIRS_GAP_M = 1.0   # its terrain starts this far ahead of the robot's start
SIM_TREADS_PER_SIDE = 10


def sim_stairs(step_m: float, treads_per_side: int = SIM_TREADS_PER_SIDE) -> TrainingTerrain:
    """`himha sim`'s `stairs:<cm>` scene (src/scene.rs): from x = SIM_STAIRS_GAP_M, treads of
    SIM_TREAD_M at 1..=10 step heights up, then 9..=0 down, each a solid box from the floor,
    SIM_LANE_M wide about y = 0; beside and beyond it the floor. The robot starts at the origin."""
    boxes = []
    heights = [step_m * (i + 1) for i in range(treads_per_side)] + \
              [step_m * (treads_per_side - 1 - i) for i in range(treads_per_side)]
    for i, z in enumerate(heights):
        if z > 0.0:
            boxes.append((SIM_STAIRS_GAP_M + (i + 0.5) * SIM_TREAD_M, 0.0, z / 2.0,
                          SIM_TREAD_M / 2.0, SIM_LANE_M / 2.0, z / 2.0))
    nx = int(round(16.0 / RES)) + 1
    ny = int(round(12.0 / RES)) + 1
    x = np.arange(nx) * RES - 3.0
    y = np.arange(ny) * RES - 6.0
    i = np.floor((x - SIM_STAIRS_GAP_M) / SIM_TREAD_M).astype(int)
    hx = np.where((i >= 0) & (i < len(heights)), np.take(heights, np.clip(i, 0, len(heights) - 1)), 0.0)
    h = np.where(np.abs(y)[:, None] <= SIM_LANE_M / 2.0, hx[None, :], 0.0)
    floor = HeightMap(np.zeros_like(h), x0=-3.0, y0=-6.0, res=RES)
    return TrainingTerrain(HeightMap(h, x0=-3.0, y0=-6.0, res=RES), 1, ["custom"], collision=floor,
                           boxes=np.array(boxes, dtype=float).reshape(-1, 6))


def fig5_terrain(kind: str, slope_deg: float = 15.0) -> HeightMap:
    """Flat ground, then from x = 1.5 m: 'stairs' (0.12 m up-steps), 'slope' (15 degrees unless
    slope_deg says otherwise) or 'flat'; FIG5_WIDTH_M across, centred on y = 0."""
    nx = int(round(14.0 / RES)) + 1
    ny = int(round(FIG5_WIDTH_M / RES)) + 1
    x = np.arange(nx) * RES - 2.0
    local = np.clip(x - 1.5, 0.0, None)
    if kind == "stairs":
        h1 = np.where(x >= 1.5, (np.floor(local / STEP_WIDTH) + 1) * 0.12, 0.0)
    elif kind == "slope":
        h1 = local * np.tan(np.radians(slope_deg))
    elif kind == "flat":
        h1 = np.zeros(nx)
    else:
        raise ValueError(kind)
    return HeightMap(np.repeat(h1[None, :], ny, axis=0), x0=-2.0, y0=-FIG5_WIDTH_M / 2.0, res=RES)
