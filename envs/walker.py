"""BipedalWalker with parameterised terrain: psi = (f, rho, s) (docs/envs.md).

* f   -- terrain friction (gymnasium's ``FRICTION``). Box2D mixes friction as sqrt(f_ground * f_leg) and the
  legs keep Box2D's default 0.2, so the effective contact friction is mu = sqrt(0.2 f): 0.63-0.78 over the
  paper's range [2, 3], 0.71 at the default 2.5.
* rho -- pit frequency: at the end of every grass segment the terrain switches to a pit (gymnasium's hardcore
  pit geometry: 1.87 m deep, 0.93 or 1.40 m wide) with probability rho. No pit reaches past the finish line.
* s   -- slope magnitude (dy/dx): an incline y += s * max(0, x - x_startpad) on every terrain height, so the
  start pad, the initial conditions and the roughness are those of the flat course.

With psi = (2.5, 0, 0) the environment reproduces gymnasium's ``BipedalWalker-v3`` exactly (same seed and
actions give identical observations and rewards). Two deliberate differences make it a benchmark:

* a fresh ``b2World`` at every reset, so a reused instance is deterministic (gymnasium's reused world drifts);
* coupled sampling: pit decisions come from a child generator and the base stream is consumed exactly as on
  the flat course, so changing rho or s never changes the grass profile, the clouds or the initial push,
  and a higher rho only adds pits (at the same grass-segment ends).

The observation is ``Dict(state=Box(24), params=Box(3))``; parameters are set per episode through
``reset(options={"params": psi})`` or, for vector-env autoreset (which passes no options), by assigning
``env.next_params = psi`` beforehand (e.g. ``envs.set_attr("next_params", [...])``). Every step's ``info``
carries the running episode metrics, so the step that ends an episode, by termination or by a TimeLimit
truncation, carries the episode's totals.
"""

from __future__ import annotations

import copy
import math

import Box2D
import numpy as np
from gymnasium import spaces
from gymnasium.envs.box2d.bipedal_walker import (
    FPS,
    HULL_POLY,
    LEG_H,
    LEG_W,
    SCALE,
    TERRAIN_GRASS,
    TERRAIN_HEIGHT,
    TERRAIN_LENGTH,
    TERRAIN_STARTPAD,
    TERRAIN_STEP,
    BipedalWalker,
)
from gymnasium.utils import EzPickle

from envs.params import EpisodeParams, param_space

SPACE = param_space("walker")

X_STARTPAD = TERRAIN_STARTPAD * TERRAIN_STEP  # the incline starts here (9.33 m)
X_INIT = X_STARTPAD / 2  # gymnasium's initial hull position
X_FINISH = (TERRAIN_LENGTH - TERRAIN_GRASS) * TERRAIN_STEP  # gymnasium's finish line (88.67 m)
PIT_DEPTH = 4 * TERRAIN_STEP
HULL_FRONT = max(x for x, _ in HULL_POLY) / SCALE  # 1.13 m ahead of the hull centre
HULL_HALF_LENGTH = 1.1  # margin around a pit for the hull's landing point (hull spans -1.0 .. +1.13 m)

# Failure classification at a -100 termination (priority pit > slip > slope > other).
FAILURES = ("none", "pit", "slip", "slope", "other")
SLIP_WINDOW = FPS  # a slip event must have happened within the last second ...
SLIP_MIN_STEPS = 5  # ... and lasted at least this many consecutive steps
SLIP_CONE_USE = 0.98  # |tangent impulse| >= 0.98 * mu * normal impulse: sliding at the friction limit
SLIP_MIN_SPEED = 0.1  # m/s of tangential speed at the contact point
SLIP_MIN_LOAD = 0.05  # normal impulse (N s) for a contact to count as loaded (excludes grazing touches)
SLOPE_WINDOW = 2.0  # metres of the hull's last travel over which the terrain gradient is averaged
# p90 of |mean gradient over SLOPE_WINDOW| on flat-course (s=0, rho=0) terrain; reproduced by
# `calibrate_slope_threshold()` (tests check it), so only inclines steeper than the roughness count.
SLOPE_THRESHOLD = 0.0819
LEG_REACH = math.hypot(LEG_H / 2, 0.4 * LEG_W)  # centre-to-corner distance of a lower leg
AIRBORNE_FRAMES = 5  # a touch-down counts as a walking step after at least this many airborne frames


def incline(x, s: float):
    """Height added by the slope s at x (zero on the start pad)."""
    return s * np.maximum(0.0, np.asarray(x, dtype=np.float64) - X_STARTPAD)


def terrain_profile(rng: np.random.Generator, pit_rng: np.random.Generator | None, rho: float, s: float) -> dict:
    """Heights of the normal (non-hardcore) gymnasium course with pits and an incline, without Box2D bodies.

    ``rng`` is consumed exactly as gymnasium's ``_generate_terrain`` consumes ``np_random`` on the flat
    course, up to where the pits (which occupy grass steps) end the course earlier. ``pit_rng`` draws one
    decision u and one width per grass-segment end, so pit sets are coupled across rho.

    Returns ``xs``, ``ys`` (edge-chain heights), ``surface`` (ys with pit floors replaced by the rim: the
    ground the walker walks on), ``pits`` ([(x0, x1, rim_y)]) and ``walls`` (pit wall polygons).
    """
    grass, pit = 0, 1
    state, oneshot = grass, False
    velocity, y, counter = 0.0, TERRAIN_HEIGHT, TERRAIN_STARTPAD
    rim_y, width, pending = 0.0, 0, 0
    xs = np.arange(TERRAIN_LENGTH) * TERRAIN_STEP
    ys, surface = np.empty(TERRAIN_LENGTH), np.empty(TERRAIN_LENGTH)
    pits, walls = [], []
    for i in range(TERRAIN_LENGTH):
        x = xs[i]
        if state == grass and not oneshot:  # gymnasium's mean-reverting random walk
            velocity = 0.8 * velocity + 0.01 * np.sign(TERRAIN_HEIGHT - y)
            if i > TERRAIN_STARTPAD:
                velocity += rng.uniform(-1, 1) / SCALE
            y += velocity
        elif state == pit and oneshot:  # two walls, `width` steps apart, PIT_DEPTH deep
            rim_y = y
            for wx in (x, x + width * TERRAIN_STEP):
                walls.append([(wx, y), (wx + TERRAIN_STEP, y), (wx + TERRAIN_STEP, y - PIT_DEPTH), (wx, y - PIT_DEPTH)])
            pits.append((x, x + (width + 1) * TERRAIN_STEP, rim_y))
            counter = width + 2
        elif state == pit:
            y = rim_y - PIT_DEPTH if counter > 1 else rim_y
        oneshot = False
        ys[i] = y
        surface[i] = rim_y if state == pit else y
        counter -= 1
        if counter == 0:
            if state == grass:
                counter = rng.integers(TERRAIN_GRASS // 2, TERRAIN_GRASS)
                if pit_rng is not None:
                    u, w = pit_rng.random(), int(pit_rng.integers(3, 5))
                    # The pit occupies steps i+1 .. i+w+2; it must end before the finish line.
                    if u < rho and xs[i] + (w + 2) * TERRAIN_STEP < X_FINISH:
                        state, width, pending = pit, w, counter
            else:  # the grass segment drawn before the pit follows it: the base stream stays aligned
                state, counter = grass, pending
            oneshot = True
    lift = incline(xs, s)
    pits = [(float(x0), float(x1), float(r + incline(x0, s))) for x0, x1, r in pits]
    walls = [[(vx, vy + float(incline(vx, s))) for vx, vy in poly] for poly in walls]
    return {"xs": xs, "ys": ys + lift, "surface": surface + lift, "pits": pits, "walls": walls}


def slope_statistic(xs: np.ndarray, surface: np.ndarray, x) -> np.ndarray:
    """|mean terrain gradient| over the SLOPE_WINDOW metres behind x."""
    x = np.asarray(x, dtype=np.float64)
    return np.abs(np.interp(x, xs, surface) - np.interp(x - SLOPE_WINDOW, xs, surface)) / SLOPE_WINDOW


def calibrate_slope_threshold(n_terrains: int = 200, seed: int = 0, quantile: float = 0.9) -> float:
    """The slope-failure threshold: the p90 of `slope_statistic` on flat courses (s = 0, rho = 0).

    Sampled every 0.1 m between the end of the start pad (+ the window) and the finish line on
    ``n_terrains`` courses from seeds seed, seed+1, ...
    """
    x = np.arange(X_STARTPAD + SLOPE_WINDOW, X_FINISH, 0.1)
    stats = []
    for k in range(n_terrains):
        prof = terrain_profile(np.random.default_rng(seed + k), None, 0.0, 0.0)
        stats.append(slope_statistic(prof["xs"], prof["surface"], x))
    return float(np.quantile(np.concatenate(stats), quantile))


class BipedalWalkerTerrain(EpisodeParams, BipedalWalker):
    """gymnasium's BipedalWalker (normal mode) with friction, pits and slope set per episode."""

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": FPS}
    space = SPACE

    def __init__(self, render_mode: str | None = None, params=None):
        """``params``: the parameters of episodes that are given none (default: gymnasium's (2.5, 0, 0))."""
        super().__init__(render_mode=render_mode, hardcore=False)
        EzPickle.__init__(self, render_mode, params)
        self._init_params(params)
        self.observation_space = spaces.Dict({"state": self.observation_space, "params": self._params_box()})
        self.pits: list[tuple[float, float, float]] = []

    # -- episode ----------------------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        self.psi = self._episode_params(options)
        self._psi_obs = self.psi.astype(np.float32)
        self._destroy()
        self.world = Box2D.b2World()  # a fresh world: a reused one carries solver state across episodes
        self.fd_polygon.friction = self.fd_edge.friction = float(self.psi[0])  # fixtures copy it at creation
        self._t = 0
        self._failure = "none"
        self._next_pit = 0
        self._last_slip_t: int | None = None
        self._slip_run = [0, 0]
        self._airborne = [None, None]  # frames since lift-off per lower leg; None until its first contact
        self._last_touchdown: int | None = None
        self._walking_steps = 0
        # The base reset seeds np_random, builds the course through `_generate_terrain` and takes one step.
        obs, _ = super().reset(seed=seed)
        return obs, self._info()

    def _generate_terrain(self, hardcore: bool) -> None:
        del hardcore  # the pits come from rho; gymnasium's stumps and stairs are not part of this benchmark
        _, rho, s = (float(v) for v in self.psi)
        pit_rng = self.np_random.spawn(1)[0]  # a child stream: does not advance np_random
        # Pits occupy grass steps, so the course with pits consumes fewer base draws than the flat one. Draw it
        # from a copy and advance np_random as the flat course does: the clouds and the initial push that
        # gymnasium draws next are then the same for every rho.
        prof = terrain_profile(copy.deepcopy(self.np_random), pit_rng, rho, s)
        terrain_profile(self.np_random, None, 0.0, 0.0)
        self.terrain, self.pits = [], prof["pits"]
        self._xs, self._surface = prof["xs"], prof["surface"]
        self.terrain_x, self.terrain_y = list(prof["xs"]), list(prof["ys"])
        for poly in prof["walls"]:
            self.fd_polygon.shape.vertices = poly
            t = self.world.CreateStaticBody(fixtures=self.fd_polygon)
            t.color1, t.color2 = (255, 255, 255), (153, 153, 153)
            self.terrain.append(t)
        self.terrain_poly = []
        for i in range(TERRAIN_LENGTH - 1):
            edge = [(self.terrain_x[i], self.terrain_y[i]), (self.terrain_x[i + 1], self.terrain_y[i + 1])]
            self.fd_edge.shape.vertices = edge
            t = self.world.CreateStaticBody(fixtures=self.fd_edge)
            t.color1 = t.color2 = (76, 255 if i % 2 == 0 else 204, 76)
            self.terrain.append(t)
            self.terrain_poly.append((edge + [(edge[1][0], 0), (edge[0][0], 0)], (102, 153, 76)))
        self.terrain.reverse()  # gymnasium's body order, so the flat course's contacts resolve identically

    def step(self, action):
        state, reward, terminated, truncated, _ = super().step(action)
        self._t += 1
        hull_x = float(self.hull.position.x)
        while self._next_pit < len(self.pits) and hull_x + HULL_FRONT >= self.pits[self._next_pit][0]:
            self._next_pit += 1  # pits encountered so far
        self._track_legs()
        if terminated and reward == -100:
            self._failure = self._classify_failure(hull_x)
        return {"state": state, "params": self._psi_obs.copy()}, reward, terminated, truncated, self._info()

    # -- metrics ----------------------------------------------------------------------------------------------
    def _track_legs(self) -> None:
        """Walking steps (alternating touch-downs) and sustained slip of the lower legs, once per step."""
        for k, leg in enumerate((self.legs[1], self.legs[3])):
            if leg.ground_contact:
                if self._airborne[k] is not None and self._airborne[k] >= AIRBORNE_FRAMES and self._last_touchdown != k:
                    self._walking_steps += 1
                if self._airborne[k] != 0:
                    self._last_touchdown = k
                self._airborne[k] = 0
                self._slip_run[k] = self._slip_run[k] + 1 if self._leg_slipping(leg) else 0
                if self._slip_run[k] >= SLIP_MIN_STEPS:
                    self._last_slip_t = self._t
            else:
                if self._airborne[k] is not None:
                    self._airborne[k] += 1
                self._slip_run[k] = 0

    @staticmethod
    def _leg_slipping(leg) -> bool:
        """A loaded contact of this leg slides at the friction limit (friction cone saturated and moving)."""
        # Cheap bound first: no point of the leg moves faster than |v| + |omega| * LEG_REACH.
        if leg.linearVelocity.length + abs(leg.angularVelocity) * LEG_REACH <= SLIP_MIN_SPEED:
            return False
        for edge in leg.contacts:
            c = edge.contact
            if not c.touching:
                continue
            mu = c.friction
            points = c.manifold.points
            for k in range(c.manifold.pointCount):
                n_imp, t_imp = points[k].normalImpulse, points[k].tangentImpulse
                if n_imp > SLIP_MIN_LOAD and abs(t_imp) >= SLIP_CONE_USE * mu * n_imp:
                    wm = c.worldManifold  # only now: the slow part, needed for the speed check
                    nx, ny = wm.normal
                    vx, vy = leg.GetLinearVelocityFromWorldPoint(wm.points[k])
                    if abs(-ny * vx + nx * vy) > SLIP_MIN_SPEED:
                        return True
        return False

    def _classify_failure(self, hull_x: float) -> str:
        """Label a -100 termination: pit > slip > slope > other (docs/envs.md)."""
        if self.game_over:
            x_contact = hull_x
            for edge in self.hull.contacts:
                if edge.contact.touching and edge.contact.manifold.pointCount > 0:
                    x_contact = float(edge.contact.worldManifold.points[0][0])
                    break
            for k, (x0, x1, _) in enumerate(self.pits):
                if x0 - HULL_HALF_LENGTH <= x_contact <= x1 + HULL_HALF_LENGTH:
                    # a fall counts its pit as encountered (its margin reaches before the encounter rule's)
                    self._next_pit = max(self._next_pit, k + 1)
                    return "pit"
        if self._last_slip_t is not None and self._t - self._last_slip_t < SLIP_WINDOW:
            return "slip"
        if slope_statistic(self._xs, self._surface, hull_x) > SLOPE_THRESHOLD:
            return "slope"
        return "other"

    def _info(self) -> dict:
        return {
            "failure": self._failure,
            "pits": len(self.pits),
            "pits_encountered": self._next_pit,
            "pit_falls": int(self._failure == "pit"),
            "walking_steps": self._walking_steps,
            "distance": float(self.hull.position.x) - X_INIT,
            "params": self._psi_obs.copy(),
        }
