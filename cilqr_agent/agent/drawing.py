"""The planner's plans drawn in highway-env's own window and videos: :func:`draw_plans`.

What is drawn on every rendered frame, in world coordinates through the viewer's ``WorldSurface``:

* the chosen plan (green), the other candidate plans (grey) and, from a safety shield, the proposal's
  rollout when it was refused (red) and the plan that replaced it (blue);
* the obstacle ellipses of the chosen plan's problem every ``ELLIPSE_EVERY`` steps over the horizon
  (orange outlines, fading with time).

highway-env calls one drawing callback, ``EnvViewer.agent_display``, a class attribute shared by every
viewer in the process. :func:`draw_plans` installs one dispatcher there the first time it is needed: it
draws, on each viewer, the plans of the env that viewer belongs to (and calls whatever callback was there
before), and it puts the previous callback back once the last drawing is closed. Nothing is computed unless
the env renders: the work is done inside the callback, which only a render calls.

    >>> env = make_env("highway-fast-v0", render_mode="rgb_array")
    >>> policy = CILQRPolicy(env)
    >>> drawing = draw_plans(env, policy)     # policy.last_plan is drawn on every env.render()
    >>> ...
    >>> drawing.close()                       # or env.close() through a wrapper that owns it
"""

from __future__ import annotations

import numpy as np

ELLIPSE_EVERY = 10       # an obstacle's ellipse is drawn every this many planner steps
ELLIPSE_POINTS = 16      # points around each ellipse
CHOSEN = (40, 200, 60)
CANDIDATE = (150, 150, 150)
ELLIPSE = (255, 150, 0)
TEXT = (230, 230, 230)


class PlanDrawing:
    """Draws ``source.last_plan`` (a :class:`~cilqr_agent.planning.planner.Plan` or None) on ``env``'s viewer.

    ``source`` may also offer ``drawing_overlay()``: ``(paths, lines of text)``, paths ``[(xy (M, 2), rgb)]``
    drawn over the plans (a shield's refused proposal, its repair) and a status shown on highway-env's agent
    panel where it has one (``human`` mode).
    """

    def __init__(self, env, source) -> None:
        self.env = env.unwrapped
        self.source = source
        self.closed = False

    def owns(self, sim_surface) -> bool:
        viewer = getattr(self.env, "viewer", None)
        return viewer is not None and viewer.sim_surface is sim_surface

    def draw(self, agent_surface, sim_surface) -> None:
        import pygame

        plan = getattr(self.source, "last_plan", None)
        overlay = getattr(self.source, "drawing_overlay", None)
        paths, text = overlay() if overlay is not None else ((), ())
        if plan is not None:
            chosen = _chosen_candidate(plan)
            if chosen is not None:
                _draw_ellipses(pygame, sim_surface, chosen.problem.obstacles)
            for candidate in plan.candidates:
                if candidate is not chosen:
                    _polyline(pygame, sim_surface, candidate.result.states[:, :2], CANDIDATE, 1)
            _polyline(pygame, sim_surface, plan.xy, CHOSEN, 3)
        for xy, color in paths:
            _polyline(pygame, sim_surface, xy, color, 2)
        viewer = getattr(self.env, "viewer", None)
        if agent_surface is not None and text and viewer is not None and not viewer.offscreen:
            _text_panel(pygame, agent_surface, text)

    def close(self) -> None:
        """Stop drawing (the dispatcher leaves ``EnvViewer.agent_display`` as it found it once none is left)."""
        if not self.closed:
            self.closed = True
            _Dispatcher.remove(self)


def draw_plans(env, source) -> PlanDrawing:
    """Draw ``source.last_plan`` (a :class:`~cilqr_agent.agent.policy.CILQRPolicy`, or anything with a
    ``last_plan``) on every frame ``env`` renders, in its window (``human``) and its ``rgb_array`` images (so in
    videos); returns the drawing, whose :meth:`~PlanDrawing.close` stops it (until then it is held, with the
    env)."""
    drawing = PlanDrawing(env, source)
    _Dispatcher.add(drawing)
    return drawing


class _Dispatcher:
    """The one callback installed as ``EnvViewer.agent_display`` while drawings are open."""

    drawings: set = set()  # the open drawings (held until closed: a drawing nobody keeps still draws)
    previous = None      # the callback that was there before

    @classmethod
    def add(cls, drawing: PlanDrawing) -> None:
        from highway_env.envs.common.graphics import EnvViewer

        cls.drawings.add(drawing)
        viewer = getattr(drawing.env, "viewer", None)
        if viewer is not None and not viewer.offscreen and viewer.agent_surface is None:
            viewer.extend_display()  # its window gets the agent panel (the status text)
        if EnvViewer.agent_display is not cls._display:
            cls.previous = EnvViewer.agent_display
            # Set on the class, not through set_agent_display(), which would double the height of one open window.
            EnvViewer.agent_display = cls._display
            _give_agent_surfaces(EnvViewer)

    @classmethod
    def remove(cls, drawing: PlanDrawing) -> None:
        from highway_env.envs.common.graphics import EnvViewer

        cls.drawings.discard(drawing)
        if len(cls.drawings) == 0 and EnvViewer.agent_display is cls._display:
            EnvViewer.agent_display, cls.previous = cls.previous, None

    @staticmethod
    def _display(agent_surface, sim_surface) -> None:
        for drawing in list(_Dispatcher.drawings):
            if not drawing.closed and drawing.owns(sim_surface):
                drawing.draw(agent_surface, sim_surface)
        if _Dispatcher.previous is not None:
            _Dispatcher.previous(agent_surface, sim_surface)


def _give_agent_surfaces(viewer_class) -> None:
    """Windows opened before a callback was installed have no agent surface, and highway-env asserts on one
    once a callback is set: give each a surface of its own (blitted beside the window, so nothing shows)."""
    import gc

    import pygame

    # (type(o), not isinstance: that would read __class__ of every object, which some modules warn about)
    for viewer in [o for o in gc.get_objects() if issubclass(type(o), viewer_class)]:
        if not viewer.offscreen and viewer.agent_surface is None:
            viewer.agent_surface = pygame.Surface((viewer.config["screen_width"], viewer.config["screen_height"]))


def _chosen_candidate(plan):
    """The candidate the plan came from (its lane's; the first one when none matches, e.g. a fallback)."""
    same = [c for c in plan.candidates if c.lane == plan.lane]
    return same[0] if same else (plan.candidates[0] if plan.candidates else None)


def _pixels(surface, xy: np.ndarray) -> np.ndarray:
    """World points ``(M, 2)`` [m] -> pixels of ``surface`` (``WorldSurface.pos2pix``, vectorised)."""
    return ((np.asarray(xy, dtype=float) - np.asarray(surface.origin, dtype=float)) * surface.scaling).astype(int)


def _polyline(pygame, surface, xy, color, width: int) -> None:
    xy = np.asarray(xy, dtype=float)
    xy = xy[np.all(np.isfinite(xy), axis=1)]
    if len(xy) >= 2:
        pygame.draw.lines(surface, color, False, _pixels(surface, xy).tolist(), width)


def _draw_ellipses(pygame, surface, obstacles) -> None:
    """Each obstacle's ellipse at steps 0, ELLIPSE_EVERY, ... of the horizon, fading with time."""
    if obstacles.count == 0:
        return
    steps = np.arange(0, obstacles.centers.shape[0], ELLIPSE_EVERY)
    angle = np.linspace(0.0, 2.0 * np.pi, ELLIPSE_POINTS, endpoint=False)
    c, h, ax = obstacles.centers[steps], obstacles.headings[steps], obstacles.half_axes[steps]  # (S, J, ...)
    local_x = ax[..., 0, None] * np.cos(angle)  # (S, J, P)
    local_y = ax[..., 1, None] * np.sin(angle)
    ch, sh = np.cos(h)[..., None], np.sin(h)[..., None]
    px = c[..., 0, None] + ch * local_x - sh * local_y
    py = c[..., 1, None] + sh * local_x + ch * local_y
    pix = _pixels(surface, np.stack([px, py], axis=-1).reshape(-1, 2)).reshape(px.shape + (2,))
    width, height = surface.get_size()
    for i in range(len(steps)):
        fade = 1.0 - 0.7 * i / max(len(steps) - 1, 1)
        color = tuple(int(255 - fade * (255 - v)) for v in ELLIPSE)
        for j in range(obstacles.count):
            points = pix[i, j]
            if points[:, 0].max() < 0 or points[:, 0].min() > width or points[:, 1].max() < 0 \
                    or points[:, 1].min() > height:
                continue  # off screen
            pygame.draw.lines(surface, color, True, points.tolist(), 1)


def _text_panel(pygame, surface, lines) -> None:
    surface.fill((30, 30, 30))
    font = pygame.font.Font(None, 20)
    for i, line in enumerate(lines):
        surface.blit(font.render(str(line), True, TEXT), (8, 6 + 18 * i))


__all__ = ["PlanDrawing", "draw_plans"]
