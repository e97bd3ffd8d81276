"""Drawing of the ball and beam: ``rgb_array`` frames and the pygame window for ``"human"``."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from ballbeam_env.params import PlantParams

__all__ = ["Renderer"]

WIDTH, HEIGHT = 600, 400
EXAGGERATION = 2.0  # the lever arm and the beam's tilt are drawn this many times larger


class Renderer:
    """Draws the beam, the ball, the reference marker and the servo arm with its link.

    The servo is at the beam's left end (negative z, where the report's sensor is noisiest); the
    beam pivots at the right end. The lever arm, and with it the beam's tilt, is drawn
    ``EXAGGERATION`` times larger than life so that it can be seen.
    """

    def __init__(self, params: PlantParams, mode: str, fps: int):
        try:
            import pygame
            from pygame import gfxdraw
        except ImportError as exc:  # pragma: no cover - pygame is a dependency
            raise ImportError('rendering needs pygame: pip install "pygame>=2.1"') from exc
        self.pg, self.gfx = pygame, gfxdraw
        self.p = params
        self.mode = mode
        self.fps = fps
        self.window = None
        self.clock = None
        self.scale = 0.7 * WIDTH / params.L  # pixels per metre
        if mode == "human":
            pygame.init()
            pygame.display.init()
            self.window = pygame.display.set_mode((WIDTH, HEIGHT))
            pygame.display.set_caption("BallBeam-v0")
            self.clock = pygame.time.Clock()
        self.surf = pygame.Surface((WIDTH, HEIGHT))

    def draw(self, state: NDArray, z_ref: float, voltage: float) -> NDArray | None:
        pg, gfx, p, s = self.pg, self.gfx, self.p, self.scale
        z, _, theta, _ = (float(v) for v in state)
        surf = self.surf
        surf.fill((255, 255, 255))
        half = 0.5 * p.L * s
        cx = WIDTH / 2 + 40  # beam centre, shifted right to leave room for the servo
        pivot = np.array([cx + half, HEIGHT * 0.55])
        # Beam angle from the lever geometry: the servo end rises by r_g sin(theta) (exaggerated).
        arm = EXAGGERATION * p.r_g * s
        alpha = math.asin(max(-1.0, min(1.0, EXAGGERATION * p.r_g * math.sin(theta) / p.L)))
        direction = np.array([-math.cos(alpha), -math.sin(alpha)])  # pivot -> servo end (screen y down)
        left = pivot + direction * p.L * s

        def along(zz: float) -> NDArray:
            return pivot + direction * (0.5 * p.L - zz) * s

        def poly(points, color):
            pts = [(int(round(x)), int(round(y))) for x, y in points]
            gfx.aapolygon(surf, pts, color)
            gfx.filled_polygon(surf, pts, color)

        normal = np.array([direction[1], -direction[0]])
        if normal[1] > 0:
            normal = -normal
        thick = 6
        poly([pivot, left, left - normal * thick, pivot - normal * thick], (120, 120, 120))
        # Servo gear below the left end, its arm and the link up to the beam.
        gear = np.array([cx - half - arm, HEIGHT * 0.55 + 90])
        tip = gear + arm * np.array([math.cos(theta), -math.sin(theta)])
        gfx.filled_circle(surf, int(gear[0]), int(gear[1]), 16, (70, 70, 160))
        gfx.aacircle(surf, int(gear[0]), int(gear[1]), 16, (40, 40, 120))
        pg.draw.line(surf, (40, 40, 120), gear, tip, 5)
        pg.draw.line(surf, (90, 90, 90), tip, left, 3)
        poly([pivot, pivot + np.array([-12, 90]), pivot + np.array([12, 90])], (200, 200, 200))
        gfx.filled_circle(surf, int(pivot[0]), int(pivot[1]), 6, (60, 60, 60))
        # Reference marker (a triangle under the beam) and the ball on top of it.
        r = along(z_ref)
        poly([r + np.array([0, 8]), r + np.array([-7, 20]), r + np.array([7, 20])], (220, 60, 60))
        ball_r = 0.0127 * s
        c = along(z) + normal * (ball_r + 1)
        gfx.filled_circle(surf, int(c[0]), int(c[1]), int(ball_r), (30, 30, 30))
        gfx.aacircle(surf, int(c[0]), int(c[1]), int(ball_r), (0, 0, 0))
        # Voltage bar at the bottom: green right for positive, left for negative, 10 V full scale.
        w = int(abs(voltage) / 10.0 * (WIDTH / 2 - 20))
        x0 = WIDTH // 2 if voltage >= 0 else WIDTH // 2 - w
        pg.draw.rect(surf, (60, 170, 60), pg.Rect(x0, HEIGHT - 24, w, 12))
        pg.draw.line(surf, (0, 0, 0), (WIDTH // 2, HEIGHT - 28), (WIDTH // 2, HEIGHT - 8), 1)
        if self.mode == "human":
            self.window.blit(surf, (0, 0))
            pg.event.pump()
            self.clock.tick(self.fps)
            pg.display.flip()
            return None
        return np.transpose(np.array(pg.surfarray.pixels3d(surf)), axes=(1, 0, 2)).copy()

    def close(self) -> None:
        if self.window is not None:
            self.pg.display.quit()
            self.pg.quit()
            self.window = None
