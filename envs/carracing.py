"""CarRacing with a parameterised track and obstacles: psi = (kappa, p) (docs/envs.md).

* kappa -- track turn rate: the cap on the heading change per 3.5 m track step (gymnasium's module constant
  ``TRACK_TURN_RATE``, 0.31). It only sharpens the hairpins: the checkpoints, hence the track's overall shape,
  come from the same random draws at every kappa, and turns below the cap are unchanged. Self-overlapping
  tracks are rejected and regenerated (rare: none in 1435 tracks at kappa = 0.71, 2 in 300 at kappa = 1).
  Above kappa ~0.525 the sharpest turns are tighter than the road's half-width, so the inner road edge folds
  (small notches in the image, as in gymnasium with a larger TRACK_TURN_RATE); this is left as it is.
* p     -- obstacle probability per track tile. An obstacle is a 2 m x 2 m static *sensor* box (the car drives
  through it, so a hit never stalls the episode: the car has no reverse gear) at a random lateral offset
  on the road; the first hit of each obstacle costs -50. Decisions come from a child generator, so the track
  does not depend on p and a higher p only adds obstacles (coupled sampling).

With psi = (0.31, 0) the environment reproduces gymnasium's ``CarRacing-v3``: same tracks, same rewards and,
from a faster renderer, observations within a mean |delta| of 1 grey level (measured: 0.2 on average, 0.8 in
the worst frame, during the zoom-in). Differences from gymnasium:

* a fresh ``b2World`` at every reset, so a reused instance is deterministic;
* bounded track generation (``RuntimeError`` after ``MAX_TRACK_ATTEMPTS`` failed attempts) that also rejects
  self-overlapping tracks, which gymnasium accepts (crossing roads give rewards for far-away tiles);
* the curb threshold stays at its kappa=0.31 value (0.062 rad per step), so curbs mark actual curvature;
* lap completion works: gymnasium 1.4.0 checks it only on a tile's first visit, which never happens for tile 0
  (visited at reset), so its episodes end only when every tile is visited. Here touching tile 0 with any wheel
  after visiting more than ``lap_complete_percent`` of the tiles ends the episode;
* ``state_pixels`` (the observation) is drawn by a vectorised renderer, about 10x faster (see
  ``_render_state_pixels``); ``rgb_array`` and ``human`` use gymnasium's renderer and show the obstacles too.

The observation is ``Dict(image=Box(0, 255, (96, 96, 3), uint8), params=Box(2))``. Parameters are set per
episode through ``reset(options={"params": psi})`` or, for vector-env autoreset (which passes no options), by
assigning ``env.next_params = psi`` beforehand. Every step's ``info`` carries the running episode metrics:
``collisions``, ``obstacles``, ``obstacles_encountered`` (the hull came within ``ENCOUNTER_RADIUS`` of the
obstacle, or hit it), ``collision_ratio`` = collisions / max(1, encountered), ``tiles_visited``, ``tiles_total``,
``grass_ratio`` (wheel-frames on grass / wheel-frames on road; a wheel is on grass when it touches no tile) and
``params``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import Box2D
import gymnasium as gym
import numpy as np
import pygame
from Box2D.b2 import contactListener, fixtureDef, polygonShape
from gymnasium import spaces
from gymnasium.envs.box2d.car_dynamics import SIZE, WHEEL_R, WHEEL_W, WHEEL_WHITE, Car
from gymnasium.envs.box2d.car_racing import (
    BORDER,
    BORDER_MIN_COUNT,
    GRASS_DIM,
    PLAYFIELD,
    SCALE,
    STATE_H,
    STATE_W,
    TRACK_DETAIL_STEP,
    TRACK_RAD,
    TRACK_WIDTH,
    WINDOW_H,
    WINDOW_W,
    ZOOM,
    CarRacing,
)
from gymnasium.utils import EzPickle

from envs.params import EpisodeParams, param_space

SPACE = param_space("carracing")

CHECKPOINTS = 12
CURB_THRESHOLD = 0.31 * 0.2  # gymnasium's TRACK_TURN_RATE * 0.2 at the default kappa, fixed
MAX_TRACK_ATTEMPTS = 100
OVERLAP_MIN_SEPARATION = 12  # centre-line points further apart than this along the track ...
OVERLAP_DISTANCE = 2 * TRACK_WIDTH  # ... must be at least a road width apart

OBSTACLE_HALF_SIZE = 1.0  # a 2 m x 2 m box: about 3 x 4 px in the 96 x 96 observation
OBSTACLE_SKIP_START = 8  # the car starts on tile 0: keep ~28 m of clear road ahead
OBSTACLE_SKIP_END = 2
OBSTACLE_LATERAL = 0.6  # offset U(-0.6, 0.6) * TRACK_WIDTH: always leaves room for the 2.4 m wide car
OBSTACLE_COLOR = (255, 220, 0)  # differs from road and grass in hue and luminance
COLLISION_PENALTY = 50.0
ENCOUNTER_RADIUS = TRACK_WIDTH + 2.0

# Fast renderer: the scene is drawn at SS x the observation (an odd factor reproduces the rounding of
# gymnasium's 1000x800 -> 96x96 smoothscale), the indicator bar at gymnasium's own resolution.
SS = 3
BAR_TOP = WINDOW_H - 5 * WINDOW_H // 40  # gymnasium's indicator bar covers rows 700..800 of the flipped window
SCENE_ROWS = round(STATE_H * BAR_TOP / WINDOW_H)  # 84 observation rows of scene, 12 of indicator bar
FX, FY = SS * STATE_W / WINDOW_W, SS * STATE_H / WINDOW_H  # window pixels -> supersampled scene pixels
CULL_SLACK = 4.0  # window pixels (> one scene pixel): pygame fills up to a pixel beyond a polygon's edge


def _grass_patches() -> np.ndarray:
    """gymnasium's 400 grass squares (one per 2 x 2 block of a GRASS_DIM grid), in its draw order."""
    origins = np.array([(GRASS_DIM * x, GRASS_DIM * y) for x in range(-20, 20, 2) for y in range(-20, 20, 2)])
    return origins[:, None, :] + GRASS_DIM * np.array([(1.0, 0.0), (0.0, 0.0), (0.0, 1.0), (1.0, 1.0)])


GRASS_PATCHES = _grass_patches()
PLAYFIELD_QUAD = PLAYFIELD * np.array([[(1.0, 1.0), (1.0, -1.0), (-1.0, -1.0), (-1.0, 1.0)]])  # the background

Point = tuple[float, float, float, float]  # (polar angle alpha, heading beta, x, y) of a centre-line point


# -- track generation (pure functions of the generator, so tests can inspect them) ------------------------------
def centre_line(rng: np.random.Generator, kappa: float) -> list[Point] | None:
    """One attempt at gymnasium's closed track with turn-rate cap ``kappa``, or None if it does not close.

    The car pursues 12 noisy checkpoints around a circle, turning by at most ``kappa`` per TRACK_DETAIL_STEP;
    one lap is cut out between two crossings of the start angle. The arithmetic follows gymnasium's
    ``_create_track`` operation for operation, so kappa = 0.31 gives its tracks bit for bit.
    """
    checkpoints = []
    for c in range(CHECKPOINTS):
        noise = rng.uniform(0, 2 * math.pi * 1 / CHECKPOINTS)
        alpha = 2 * math.pi * c / CHECKPOINTS + noise
        rad = rng.uniform(TRACK_RAD / 3, TRACK_RAD)
        if c == 0:
            alpha, rad = 0.0, 1.5 * TRACK_RAD
        elif c == CHECKPOINTS - 1:
            alpha, rad = 2 * math.pi * c / CHECKPOINTS, 1.5 * TRACK_RAD
        checkpoints.append((alpha, rad * math.cos(alpha), rad * math.sin(alpha)))
    start_alpha = 2 * math.pi * (-0.5) / CHECKPOINTS

    x, y, beta = 1.5 * TRACK_RAD, 0.0, 0.0
    dest_i, laps, other_side = 0, 0, False
    points: list[Point] = []
    for _ in range(2500):  # gymnasium's no_freeze bound
        alpha = math.atan2(y, x)
        if other_side and alpha > 0:
            laps += 1
            other_side = False
        if alpha < 0:
            other_side = True
            alpha += 2 * math.pi
        while True:  # the next checkpoint ahead; past the last one, alpha is taken one turn back
            dest_alpha, dest_x, dest_y = checkpoints[dest_i % CHECKPOINTS]
            if alpha <= dest_alpha:
                break
            dest_i += 1
            if dest_i % CHECKPOINTS == 0:
                alpha -= 2 * math.pi
        lat_x, lat_y = math.cos(beta), math.sin(beta)  # lateral unit vector; the heading is (-lat_y, lat_x)
        proj = lat_x * (dest_x - x) + lat_y * (dest_y - y)
        while beta - alpha > 1.5 * math.pi:
            beta -= 2 * math.pi
        while beta - alpha < -1.5 * math.pi:
            beta += 2 * math.pi
        prev_beta = beta
        proj *= SCALE
        if proj > 0.3:
            beta -= min(kappa, abs(0.001 * proj))  # proportional steering, capped by kappa
        if proj < -0.3:
            beta += min(kappa, abs(0.001 * proj))
        x += -lat_y * TRACK_DETAIL_STEP
        y += lat_x * TRACK_DETAIL_STEP
        points.append((alpha, prev_beta * 0.5 + beta * 0.5, x, y))
        if laps > 4:
            break

    crossings = [i for i in range(len(points) - 1, 0, -1) if points[i][0] > start_alpha >= points[i - 1][0]]
    if len(crossings) < 2:
        return None
    track = points[crossings[1] : crossings[0] - 1]
    if len(track) < 2 * OVERLAP_MIN_SEPARATION:
        return None
    # gymnasium's closure test: the head-tail gap, weighted by the first lateral direction
    b0 = track[0][1]
    gx, gy = math.cos(b0) * (track[0][2] - track[-1][2]), math.sin(b0) * (track[0][3] - track[-1][3])
    if math.sqrt(gx * gx + gy * gy) > TRACK_DETAIL_STEP:
        return None
    return track


def self_overlapping(track: list[Point]) -> bool:
    """True if two centre-line points more than OVERLAP_MIN_SEPARATION steps apart (cyclically) are closer than
    OVERLAP_DISTANCE, i.e. the road runs over itself."""
    xy = np.array([(p[2], p[3]) for p in track])
    n = len(xy)
    k = np.arange(n)
    sep = np.abs(k[:, None] - k[None, :])
    sep = np.minimum(sep, n - sep)
    d = xy[:, None, :] - xy[None, :, :]
    close = np.einsum("ijk,ijk->ij", d, d) < OVERLAP_DISTANCE**2
    return bool(np.any(close & (sep > OVERLAP_MIN_SEPARATION)))


def curbs(track: list[Point]) -> list[bool]:
    """gymnasium's red-white curb flags: tiles in runs of BORDER_MIN_COUNT same-direction turns above
    CURB_THRESHOLD, widened backwards by BORDER_MIN_COUNT tiles (in place, as gymnasium does, so the
    widening carries a little further across the start)."""
    n = len(track)
    flags = []
    for i in range(n):
        d = [track[i - k][1] - track[i - k - 1][1] for k in range(BORDER_MIN_COUNT)]
        flags.append(all(abs(v) > CURB_THRESHOLD for v in d) and abs(sum(np.sign(d))) == BORDER_MIN_COUNT)
    for i in range(n):
        for k in range(BORDER_MIN_COUNT):
            flags[i - k] |= flags[i]
    return flags


# -- Box2D markers (body.userData: ``contact.fixtureA.body`` is a fresh proxy on every access) -----------------
@dataclass(eq=False)  # identity hashing: wheels keep the tiles they touch in a set
class Tile:
    idx: int
    color: np.ndarray  # gymnasium's road_poly holds this array: contact repaints it in place
    poly: int  # index into the fast renderer's polygon arrays
    road_visited: bool = False
    road_friction: float = 1.0  # read by gymnasium's Car.step


@dataclass(eq=False)
class Obstacle:
    k: int
    tile: int
    x: float
    y: float
    hit: bool = False


class _Hull:
    """userData of the car's hull (gymnasium's wheels are their own userData)."""


_HULL = _Hull()


class _ContactListener(contactListener):
    def __init__(self, env: CarRacingObstacles):
        super().__init__()
        self.env = env

    def BeginContact(self, contact):
        self.env._contact(contact, True)

    def EndContact(self, contact):
        self.env._contact(contact, False)


class CarRacingObstacles(EpisodeParams, CarRacing):
    """gymnasium's CarRacing with turn rate kappa and obstacle probability p set per episode."""

    space = SPACE

    def __init__(
        self,
        render_mode: str | None = None,
        params=None,
        lap_complete_percent: float = 0.95,
        domain_randomize: bool = False,
        continuous: bool = True,
        verbose: bool = False,
    ):
        """``params``: the parameters of episodes that are given none (default: gymnasium's (0.31, 0.05))."""
        super().__init__(render_mode, verbose, lap_complete_percent, domain_randomize, continuous)
        EzPickle.__init__(self, render_mode, params, lap_complete_percent, domain_randomize, continuous, verbose)
        self._init_params(params)
        self.observation_space = spaces.Dict({"image": self.observation_space, "params": self._params_box()})
        self._psi_obs = self.psi.astype(np.float32)
        self._listener = _ContactListener(self)
        self.world = Box2D.b2World((0, 0), contactListener=self._listener)
        # Reused definitions: pybox2d leaks ~300 bytes for every shape object created per body.
        self.fd_tile = fixtureDef(shape=polygonShape(vertices=[(0, 0), (1, 0), (1, -1), (0, -1)]), isSensor=True)
        self._fd_obstacle = fixtureDef(shape=polygonShape(box=(OBSTACLE_HALF_SIZE, OBSTACLE_HALF_SIZE)), isSensor=True)
        self.road: list = []
        self.tiles: list[Tile] = []
        self.obstacles: list[Obstacle] = []
        self._obstacle_bodies: list = []
        self.track_attempts = 0
        self._surfaces: tuple | None = None  # the fast renderer's surfaces, created on first use
        self._font: pygame.font.Font | None = None

    @property
    def kappa(self) -> float:
        return float(self.psi[0])

    @property
    def p(self) -> float:
        return float(self.psi[1])

    # -- episode ----------------------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        gym.Env.reset(self, seed=seed)  # seeds np_random; gymnasium's CarRacing.reset is replaced as a whole
        self.psi = self._episode_params(options)
        self._psi_obs = self.psi.astype(np.float32)
        self._destroy()
        self.world = Box2D.b2World((0, 0), contactListener=self._listener)  # fresh: a reused one carries state
        self.reward = self.prev_reward = 0.0
        self.tile_visited_count = 0
        self.t = 0.0
        self.new_lap = False
        self._grass_frames = self._road_frames = 0
        if self.domain_randomize:
            self._reinit_colors(options.get("randomize", True) if isinstance(options, dict) else True)
        for attempt in range(1, MAX_TRACK_ATTEMPTS + 1):
            if self._create_track():
                self.track_attempts = attempt
                break
        else:
            raise RuntimeError(
                f"CarRacingObstacles: no closed, non-overlapping track in {MAX_TRACK_ATTEMPTS} attempts (kappa={self.kappa:g})"
            )
        self.car = Car(self.world, *self.track[0][1:4])
        self.car.hull.userData = _HULL
        self._build_obstacles(self._draw_obstacles())
        if self.render_mode == "human":
            self.render()
        image = CarRacing.step(self, None)[0]  # gymnasium's settling step (not our step: no metrics, no wrapping)
        return self._obs(image), self._info()

    def _destroy(self) -> None:
        # Destroy bodies explicitly (dropping the world leaks their userData), without EndContact callbacks.
        self.world.contactListener = None
        for body in self.road + self._obstacle_bodies:
            self.world.DestroyBody(body)
        if self.car is not None:
            self.car.destroy()
        self.road, self._obstacle_bodies, self.car = [], [], None

    def _create_track(self) -> bool:
        track = centre_line(self.np_random, self.kappa)
        if track is None or self_overlapping(track):
            return False
        self.road, self.tiles, self.road_poly = [], [], []
        first_poly = len(PLAYFIELD_QUAD) + len(GRASS_PATCHES)  # the fast renderer draws bg and grass first
        for i, curb in enumerate(curbs(track)):
            _, beta1, x1, y1 = track[i]
            _, beta2, x2, y2 = track[i - 1]
            c1, s1, c2, s2 = math.cos(beta1), math.sin(beta1), math.cos(beta2), math.sin(beta2)
            quad = [
                (x1 - TRACK_WIDTH * c1, y1 - TRACK_WIDTH * s1),
                (x1 + TRACK_WIDTH * c1, y1 + TRACK_WIDTH * s1),
                (x2 + TRACK_WIDTH * c2, y2 + TRACK_WIDTH * s2),
                (x2 - TRACK_WIDTH * c2, y2 - TRACK_WIDTH * s2),
            ]
            self.fd_tile.shape.vertices = quad
            body = self.world.CreateStaticBody(fixtures=self.fd_tile)
            tile = Tile(idx=i, color=self.road_color + 0.01 * (i % 3) * 255, poly=first_poly + len(self.road_poly))
            body.userData = tile
            self.road.append(body)
            self.tiles.append(tile)
            self.road_poly.append((quad, tile.color))
            if curb:
                side = np.sign(beta2 - beta1)  # which road edge: by the turn direction, as gymnasium
                quad = [
                    (x1 + side * TRACK_WIDTH * c1, y1 + side * TRACK_WIDTH * s1),
                    (x1 + side * (TRACK_WIDTH + BORDER) * c1, y1 + side * (TRACK_WIDTH + BORDER) * s1),
                    (x2 + side * (TRACK_WIDTH + BORDER) * c2, y2 + side * (TRACK_WIDTH + BORDER) * s2),
                    (x2 + side * TRACK_WIDTH * c2, y2 + side * TRACK_WIDTH * s2),
                ]
                self.road_poly.append((quad, (255, 255, 255) if i % 2 == 0 else (255, 0, 0)))
        self._n_road_poly = len(self.road_poly)
        self.track = track
        return True

    def _draw_obstacles(self) -> list[tuple[int, float, float, float]]:
        """Obstacle placements (tile, x, y, angle) from a child generator: the base stream is not advanced."""
        rng = self.np_random.spawn(1)[0]
        n = len(self.track)
        # Both draws for every tile, whatever p: obstacle sets are nested across p for the same seed.
        u = rng.random(n)
        offset = rng.uniform(-OBSTACLE_LATERAL, OBSTACLE_LATERAL, n) * TRACK_WIDTH
        placements = []
        for i in range(OBSTACLE_SKIP_START, n - OBSTACLE_SKIP_END):
            if u[i] < self.p:
                _, beta, x1, y1 = self.track[i]
                x2, y2 = self.track[i - 1][2:4]
                x = 0.5 * (x1 + x2) + offset[i] * math.cos(beta)  # mid-tile, shifted sideways
                y = 0.5 * (y1 + y2) + offset[i] * math.sin(beta)
                placements.append((i, x, y, beta))
        return placements

    def _build_obstacles(self, placements: list[tuple[int, float, float, float]]) -> None:
        """(Re)create the obstacle bodies at ``placements`` and reset the obstacle metrics."""
        for body in self._obstacle_bodies:
            self.world.DestroyBody(body)
        self._obstacle_bodies, self.obstacles = [], []
        self.road_poly = self.road_poly[: self._n_road_poly]
        h = OBSTACLE_HALF_SIZE
        for k, (tile, x, y, angle) in enumerate(placements):
            body = self.world.CreateStaticBody(position=(x, y), angle=angle, fixtures=self._fd_obstacle)
            body.userData = Obstacle(k=k, tile=tile, x=x, y=y)
            self._obstacle_bodies.append(body)
            self.obstacles.append(body.userData)
            c, s = math.cos(angle), math.sin(angle)
            corners = [(x + c * lx - s * ly, y + s * lx + c * ly) for lx, ly in ((-h, -h), (h, -h), (h, h), (-h, h))]
            self.road_poly.append((corners, OBSTACLE_COLOR))  # after road and curbs: drawn on top
        self._obstacle_xy = np.array([(ob.x, ob.y) for ob in self.obstacles], dtype=np.float64).reshape(-1, 2)
        self._encountered = np.zeros(len(self.obstacles), dtype=bool)
        self.collisions = 0
        self._build_render_arrays()

    def step(self, action):
        # gymnasium's step: car physics, world step (contacts fire: tiles, obstacles), render, reward
        image, reward, terminated, truncated, info = super().step(action)
        wheels_on_grass = sum(1 for w in self.car.wheels if not w.tiles)
        self._grass_frames += wheels_on_grass
        self._road_frames += len(self.car.wheels) - wheels_on_grass
        if len(self.obstacles):
            d = self._obstacle_xy - tuple(self.car.hull.position)
            self._encountered |= np.einsum("ij,ij->i", d, d) < ENCOUNTER_RADIUS**2
        info.update(self._info())
        return self._obs(image), reward, terminated, truncated, info

    def _contact(self, contact, begin: bool) -> None:
        a, b = contact.fixtureA.body.userData, contact.fixtureB.body.userData
        if isinstance(b, (Tile, Obstacle)):
            a, b = b, a
        is_wheel = hasattr(b, "tiles")
        if isinstance(a, Tile):
            a.color[:] = self.road_color  # gymnasium: any touch repaints the tile in plain road colour
            self._fills[a.poly] = self._road_fill
            if not is_wheel:
                return
            if not begin:
                b.tiles.remove(a)
                return
            b.tiles.add(a)
            if not a.road_visited:
                a.road_visited = True
                self.reward += 1000.0 / len(self.track)
                self.tile_visited_count += 1
            # Outside the first-visit branch (where gymnasium 1.4.0 has it, so it never fires for tile 0).
            if a.idx == 0 and self.tile_visited_count / len(self.track) > self.lap_complete_percent:
                self.new_lap = True
        elif isinstance(a, Obstacle) and begin and not a.hit and (is_wheel or b is _HULL):
            a.hit = True  # once per obstacle: the hull's 4 fixtures and 4 wheels each fire contacts
            self._encountered[a.k] = True
            self.collisions += 1
            self.reward -= COLLISION_PENALTY

    def _obs(self, image: np.ndarray) -> dict:
        return {"image": image, "params": self._psi_obs.copy()}

    def _info(self) -> dict:
        encountered = int(self._encountered.sum())
        return {
            "collisions": self.collisions,
            "obstacles": len(self.obstacles),
            "obstacles_encountered": encountered,
            "collision_ratio": self.collisions / max(1, encountered),
            "tiles_visited": self.tile_visited_count,
            "tiles_total": len(self.track),
            "grass_ratio": self._grass_frames / max(1, self._road_frames),
            "params": self._psi_obs.copy(),
        }

    # -- fast state_pixels renderer ---------------------------------------------------------------------------
    def _render(self, mode: str):
        if mode == "state_pixels" and "t" in self.__dict__:
            return self._render_state_pixels()
        return super()._render(mode)

    def _build_render_arrays(self) -> None:
        """Per reset: every static polygon in gymnasium's draw order, with bounding circles and fill colours."""
        road = np.array([poly for poly, _ in self.road_poly], dtype=np.float64).reshape(-1, 4, 2)
        self._verts = np.concatenate([PLAYFIELD_QUAD, GRASS_PATCHES, road])
        self._centres = self._verts.mean(axis=1)
        self._radii = np.sqrt(((self._verts - self._centres[:, None]) ** 2).sum(-1)).max(1)
        self._radii[0] = np.inf  # the playfield background is always drawn (outside it is black)
        as_fill = lambda color: tuple(int(c) for c in color)
        self._fills = [as_fill(self.bg_color)] + [as_fill(self.grass_color)] * len(GRASS_PATCHES)
        self._fills += [as_fill(color) for _, color in self.road_poly]
        self._road_fill = as_fill(self.road_color)
        self._car_parts = [
            (body, [[tuple(v) for v in f.shape.vertices] for f in body.fixtures], as_fill(255 * np.asarray(body.color)))
            for body in self.car.drawlist
        ]

    def _render_state_pixels(self) -> np.ndarray:
        """The 96x96 observation, drawn like gymnasium's but in a fraction of the time.

        gymnasium transforms ~800 polygons per frame in Python at 1000x800, flips and smoothscales. Here the
        polygons are culled in world space with numpy, the visible ones mapped by one affine map (the flip and
        the downscale folded in) onto a 3x supersampled 288x252 scene; the indicator bar is drawn at gymnasium's
        resolution (1000x100, exact) with a cached score text, and both are smoothscaled to 96 wide.
        """
        if self._surfaces is None:
            self._surfaces = (
                pygame.Surface((SS * STATE_W, SS * SCENE_ROWS)),
                pygame.Surface((WINDOW_W, WINDOW_H - BAR_TOP)),
                pygame.Surface((STATE_W, SCENE_ROWS)),
                pygame.Surface((STATE_W, STATE_H - SCENE_ROWS)),
                {},  # rendered score texts
            )
        scene, bar, scene_small, bar_small, texts = self._surfaces
        draw = pygame.draw.polygon
        hull = self.car.hull
        hx, hy = hull.position
        zoom = 0.1 * SCALE * max(1 - self.t, 0) + ZOOM * SCALE * min(self.t, 1)  # gymnasium's zoom-in
        c, s = math.cos(-hull.angle), math.sin(-hull.angle)
        # gymnasium's window point is zoom * R(-angle) (w - car) + (W/2, H/4); flipped (y -> H - y) and scaled:
        m00, m01, m10, m11 = FX * zoom * c, -FX * zoom * s, -FY * zoom * s, -FY * zoom * c
        o0, o1 = FX * WINDOW_W / 2, FY * (WINDOW_H - WINDOW_H / 4)

        # Cull in world space: keep polygons whose bounding circle (plus a pixel of rasterisation slack) meets the
        # scene's rectangle: window x 0..W, y H-BAR_TOP..H before the flip, in view coordinates around the car.
        pq = (self._centres - (hx, hy)) @ np.array([[c, s], [-s, c]])
        reach = self._radii + CULL_SLACK / zoom
        scene_q = (WINDOW_H - BAR_TOP / 2 - WINDOW_H / 4) / zoom  # scene centre relative to the car (at y = H/4)
        visible = np.flatnonzero(
            (np.abs(pq[:, 0]) <= WINDOW_W / 2 / zoom + reach) & (np.abs(pq[:, 1] - scene_q) <= BAR_TOP / 2 / zoom + reach)
        )
        fills = self._fills
        wx, wy = hx + s * scene_q, hy + c * scene_q  # the scene's centre in the world
        if max(abs(wx), abs(wy)) + math.hypot(WINDOW_W / 2, BAR_TOP / 2) / zoom <= PLAYFIELD:
            scene.fill(fills[0])  # the playfield background covers the scene: a fill is cheaper than its polygon
            visible = visible[1:]
        else:
            scene.fill((0, 0, 0))  # outside the playfield is black (visible during the zoom-in)
        pts = (self._verts[visible] - (hx, hy)) @ np.array([[m00, m10], [m01, m11]]) + (o0, o1)
        for i, poly in zip(visible.tolist(), pts.tolist(), strict=True):
            draw(scene, fills[i], poly)

        # The car: each body's transform composed with the view (plain floats beat numpy for 4-8 vertices).
        for body, shapes, color in self._car_parts:
            bx, by = body.position
            cb, sb = math.cos(body.angle), math.sin(body.angle)
            a00, a01, a10, a11 = m00 * cb + m01 * sb, m01 * cb - m00 * sb, m10 * cb + m11 * sb, m11 * cb - m10 * sb
            dx, dy = bx - hx, by - hy
            t0, t1 = m00 * dx + m01 * dy + o0, m10 * dx + m11 * dy + o1
            for verts in shapes:
                draw(scene, color, [(a00 * x + a01 * y + t0, a10 * x + a11 * y + t1) for x, y in verts])
            if hasattr(body, "phase"):  # gymnasium's rotating white stripe on the wheel
                phase = body.phase
                s1, s2, c1, c2 = math.sin(phase), math.sin(phase + 1.2), math.cos(phase), math.cos(phase + 1.2)
                if s1 > 0 and s2 > 0:
                    continue
                c1 = float((c1 > 0) - (c1 < 0)) if s1 > 0 else c1  # np.sign, without numpy's scalar overhead
                c2 = float((c2 > 0) - (c2 < 0)) if s2 > 0 else c2
                w, r = WHEEL_W * SIZE, WHEEL_R * SIZE
                stripe = [(-w, r * c1), (w, r * c1), (w, r * c2), (-w, r * c2)]
                draw(scene, WHEEL_WHITE, [(a00 * x + a01 * y + t0, a10 * x + a11 * y + t1) for x, y in stripe])

        bar.fill((0, 0, 0))
        self._draw_indicators(bar)
        label = f"{self.reward:04.0f}"
        if label not in texts:
            if self._font is None or not pygame.font.get_init():  # another env's close() may have quit pygame
                pygame.font.init()
                self._font = pygame.font.Font(pygame.font.get_default_font(), 42)
            if len(texts) > 4096:
                texts.clear()
            texts[label] = self._font.render(label, True, (255, 255, 255), (0, 0, 0))
        bar.blit(texts[label], texts[label].get_rect(center=(60, WINDOW_H - WINDOW_H * 2.5 / 40 - BAR_TOP)))

        pygame.transform.smoothscale(scene, scene_small.get_size(), scene_small)
        pygame.transform.smoothscale(bar, bar_small.get_size(), bar_small)
        image = np.empty((STATE_H, STATE_W, 3), dtype=np.uint8)
        image[:SCENE_ROWS] = np.frombuffer(pygame.image.tobytes(scene_small, "RGB"), np.uint8).reshape(SCENE_ROWS, STATE_W, 3)
        image[SCENE_ROWS:] = np.frombuffer(pygame.image.tobytes(bar_small, "RGB"), np.uint8).reshape(-1, STATE_W, 3)
        return image

    def _draw_indicators(self, bar: pygame.Surface) -> None:
        """gymnasium's indicators (speed, wheel speeds, steering, gyro), in bar coordinates (window y - BAR_TOP)."""
        u, h = WINDOW_W / 40, WINDOW_H / 40
        bottom = WINDOW_H - BAR_TOP
        car = self.car
        vx, vy = car.hull.linearVelocity
        vertical = [
            (math.sqrt(vx * vx + vy * vy), 5, 0.02, (255, 255, 255)),
            (car.wheels[0].omega, 7, 0.01, (0, 0, 255)),
            (car.wheels[1].omega, 8, 0.01, (0, 0, 255)),
            (car.wheels[2].omega, 9, 0.01, (51, 0, 255)),
            (car.wheels[3].omega, 10, 0.01, (51, 0, 255)),
        ]
        for value, place, gain, color in vertical:
            if abs(value) > 1e-4:
                val = gain * value
                top = bottom - (h + h * val)
                draw_quad = [(place * u, top), ((place + 1) * u, top), ((place + 1) * u, bottom - h), (place * u, bottom - h)]
                pygame.draw.polygon(bar, color, draw_quad)
        horizontal = [(car.wheels[0].joint.angle, 20, -10.0, (0, 255, 0)), (car.hull.angularVelocity, 30, -0.8, (255, 0, 0))]
        for value, place, gain, color in horizontal:
            if abs(value) > 1e-4:
                end = (place + gain * value) * u
                quad = [(place * u, bottom - 4 * h), (end, bottom - 4 * h), (end, bottom - 2 * h), (place * u, bottom - 2 * h)]
                pygame.draw.polygon(bar, color, quad)
