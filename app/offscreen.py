"""Open3D without a screen: a probe that finds a working backend in a subprocess, and a 3D renderer.

Two backends: Open3D's Filament `OffscreenRenderer` and the legacy `Visualizer(visible=False)`. What
each needs depends on the Open3D build (measured here): open3d 0.20's Filament runs on Vulkan (lavapipe
from `mesa-vulkan-drivers`) and its legacy Visualizer on Mesa EGL (docs/design.md §3); open3d-cpu 0.19's
Filament runs on Mesa EGL only with `EGL_PLATFORM=surfaceless` (else eglInitialize fails and the process
dies with SIGSEGV) and its legacy Visualizer needs OSMesa (`libosmesa6`). A failing renderer ABORTS the
whole process -- not a Python error -- so every candidate is tried first in a child process, and the
environment that worked is applied to this process before Open3D renders here. Open3D itself will not
import without `libusb-1.0-0`. When nothing works the error names the system packages to install.

The camera is an explicit pinhole (`Camera`), the same matrices for the renderer and for `project`,
so the tests can check that box pixels land where the boxes project.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
from dataclasses import dataclass, field
from enum import Enum
from functools import lru_cache

import numpy as np
import open3d as o3d

from app import colormap, scene_draw
from app.client_state import ColorMode
from lirafusion.data.frame import Boxes, Frame
from lirafusion.data.schema import LIDAR, RADAR
from lirafusion.errors import LiraFusionError
from lirafusion.geometry import BOX_EDGES, box_corners

log = logging.getLogger(__name__)

PROBE_TIMEOUT_S = 120.0  # a cold Filament start with lavapipe takes a few seconds on 2 cores
DEFAULT_SIZE = (1280, 720)  # (width, height)
DEFAULT_FOV_DEG = 60.0
POINT_SIZE_PX = 2.0
RADAR_POINT_SIZE_PX = 7.0
LINE_WIDTH_PX = 2.0


class Backend(str, Enum):
    FILAMENT = "filament"  # open3d.visualization.rendering.OffscreenRenderer (Vulkan / lavapipe)
    LEGACY_EGL = "legacy-egl"  # open3d.visualization.Visualizer(visible=False) over Mesa EGL


class OffscreenUnavailable(LiraFusionError):
    """No Open3D offscreen backend works on this machine; the message names what to install."""


_PROBE_IMPORT = "import open3d"
_PROBE_FILAMENT = """
import numpy as np, open3d as o3d
r = o3d.visualization.rendering.OffscreenRenderer(64, 48)
m = o3d.visualization.rendering.MaterialRecord(); m.shader = "defaultUnlit"
pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.random.rand(100, 3)))
r.scene.add_geometry("p", pc, m)
r.setup_camera(60.0, [0.5, 0.5, 0.5], [0.5, 0.5, 3.0], [0.0, 1.0, 0.0])
img = np.asarray(r.render_to_image())
assert img.shape == (48, 64, 3), img.shape
"""
_PROBE_LEGACY = """
import numpy as np, open3d as o3d
v = o3d.visualization.Visualizer()
assert v.create_window(width=64, height=48, visible=False), "create_window failed"
v.add_geometry(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.random.rand(100, 3))))
img = np.asarray(v.capture_screen_float_buffer(do_render=True))
assert img.shape[:2] == (48, 64), img.shape
v.destroy_window()
"""


@dataclass
class ProbeResult:
    backend: Backend | None
    problems: dict[str, str]  # backend or step -> what went wrong
    env: dict[str, str] = field(default_factory=dict)  # environment the working backend needs

    def require(self) -> Backend:
        if self.backend is not None:
            os.environ.update({k: v for k, v in self.env.items() if k not in os.environ})
            return self.backend
        raise OffscreenUnavailable(_explain(self.problems))


def _candidate_envs() -> list[dict[str, str]]:
    """Environments to try: as given, then (headless only) Mesa's surfaceless EGL platform."""
    if os.environ.get("DISPLAY") or os.environ.get("EGL_PLATFORM"):
        return [{}]
    return [{}, {"EGL_PLATFORM": "surfaceless"}]


def _run_probe(code: str, timeout: float, extra_env: dict[str, str] | None = None) -> str | None:
    """None if `code` runs cleanly in a fresh interpreter, else a one-line reason (crash, abort, timeout)."""
    env = dict(os.environ, **(extra_env or {}))
    try:
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout, env=env)
    except subprocess.TimeoutExpired:
        return f"timed out after {timeout:.0f} s"
    if r.returncode == 0:
        return None
    tail = (r.stderr or r.stdout).strip().splitlines()
    detail = tail[-1] if tail else ""
    if r.returncode < 0:
        return f"killed by signal {-r.returncode} (the process aborted) {detail}".strip()
    return f"exit {r.returncode}: {detail}"


def _explain(problems: dict[str, str]) -> str:
    lines = ["no Open3D offscreen rendering backend works on this machine:"]
    lines += [f"  {k}: {v}" for k, v in problems.items()]
    if "import" in problems:
        if "libusb" in problems["import"]:
            lines.append("install the system package libusb-1.0-0 (apt-get install libusb-1.0-0): Open3D needs it to import")
        else:
            lines.append("Open3D does not import: install open3d (or open3d-cpu) into this environment")
    else:
        lines.append(
            "install Mesa's EGL/GL and Vulkan drivers for the Filament renderer (apt-get install libegl1 libgl1 "
            "libgl1-mesa-dri libvulkan1 mesa-vulkan-drivers), or OSMesa for open3d-cpu's legacy renderer "
            "(apt-get install libosmesa6)"
        )
    return "\n".join(lines)


@lru_cache(maxsize=1)
def probe_backends(timeout: float = PROBE_TIMEOUT_S) -> ProbeResult:
    """Find a working backend, each tried in a child process (Filament first: it draws wide lines)."""
    problems: dict[str, str] = {}
    err = _run_probe(_PROBE_IMPORT, timeout)
    if err is not None:
        problems["import"] = err
        return ProbeResult(None, problems)
    for backend, code in ((Backend.FILAMENT, _PROBE_FILAMENT), (Backend.LEGACY_EGL, _PROBE_LEGACY)):
        for extra in _candidate_envs():
            err = _run_probe(code, timeout, extra)
            where = backend.value + "".join(f" {k}={v}" for k, v in extra.items())
            if err is None:
                log.info("offscreen rendering: using %s", where)
                return ProbeResult(backend, problems, extra)
            problems[where] = err
            log.info("offscreen backend %s unavailable: %s", where, err)
    return ProbeResult(None, problems)


# ----- camera -----


@dataclass(frozen=True)
class Camera:
    """A pinhole camera looking from `eye` at `target`; OpenCV axes (x right, y down, z forward)."""

    eye: tuple[float, float, float]
    target: tuple[float, float, float]
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    fov_deg: float = DEFAULT_FOV_DEG  # vertical
    width: int = DEFAULT_SIZE[0]
    height: int = DEFAULT_SIZE[1]

    @property
    def intrinsic(self) -> np.ndarray:
        f = 0.5 * self.height / np.tan(np.deg2rad(self.fov_deg) / 2)
        return np.array([[f, 0.0, self.width / 2], [0.0, f, self.height / 2], [0.0, 0.0, 1.0]])

    @property
    def extrinsic(self) -> np.ndarray:
        """4x4 world -> camera."""
        eye, target, up = (np.asarray(v, dtype=np.float64) for v in (self.eye, self.target, self.up))
        z = target - eye
        z /= np.linalg.norm(z)
        x = np.cross(z, up)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        r = np.stack([x, y, z])
        out = np.eye(4)
        out[:3, :3] = r
        out[:3, 3] = -r @ eye
        return out

    def project(self, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) world points -> (N, 2) pixel (u, v) and (N,) depth (> 0 in front of the camera)."""
        xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
        cam = xyz @ self.extrinsic[:3, :3].T + self.extrinsic[:3, 3]
        depth = cam[:, 2]
        uvw = cam @ self.intrinsic.T
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = uvw[:, :2] / uvw[:, 2:3]
        return uv, depth


def chase_camera(frame: Frame, width: int = DEFAULT_SIZE[0], height: int = DEFAULT_SIZE[1]) -> Camera:
    """The chase view (`scene_draw.chase_view`): behind and above the ego, looking ahead."""
    eye, target = scene_draw.chase_view(frame)
    return Camera(tuple(float(v) for v in eye), tuple(float(v) for v in target), width=width, height=height)


# ----- rendering -----


@dataclass
class BoxSet:
    boxes: Boxes
    color: tuple[int, int, int]


def box_lineset_arrays(boxes: Boxes) -> tuple[np.ndarray, np.ndarray]:
    """(N*8, 3) corner points and (N*13, 2) line indices: 12 edges and the heading line per box."""
    n = len(boxes)
    corners = box_corners(boxes.center, boxes.lwh, boxes.yaw)  # (N, 8, 3)
    top_centre = corners[:, 4:8].mean(axis=1, keepdims=True)
    front_mid = 0.5 * (corners[:, 4:5] + corners[:, 5:6])
    pts = np.concatenate([corners, top_centre, front_mid], axis=1)  # (N, 10, 3)
    lines = np.concatenate([BOX_EDGES, [[8, 9]]], axis=0)  # (13, 2)
    idx = lines[None] + 10 * np.arange(n)[:, None, None]
    return pts.reshape(-1, 3), idx.reshape(-1, 2)


class OffscreenRenderer:
    """Renders frames with one Open3D backend; reuse one instance for many images (start-up is slow)."""

    def __init__(self, width: int = DEFAULT_SIZE[0], height: int = DEFAULT_SIZE[1], backend: Backend | None = None):
        self.width, self.height = width, height
        self.backend = backend or probe_backends().require()
        self._o3d = o3d
        if self.backend is Backend.FILAMENT:
            self._r = o3d.visualization.rendering.OffscreenRenderer(width, height)
            self._r.scene.set_background(np.array([*colormap.BACKGROUND_RGB, 255.0]) / 255.0)
            self._r.scene.view.set_post_processing(False)  # no tone mapping: colours stay as given
        else:
            self._vis = o3d.visualization.Visualizer()
            if not self._vis.create_window(width=width, height=height, visible=False):
                raise OffscreenUnavailable("the legacy Open3D Visualizer could not open an EGL context")
            opt = self._vis.get_render_option()
            opt.background_color = np.array(colormap.BACKGROUND_RGB) / 255.0
            opt.point_size = POINT_SIZE_PX
            opt.line_width = LINE_WIDTH_PX

    def _geometries(self, frame: Frame, box_sets: list[BoxSet], color_mode: ColorMode, show_radar: bool):
        o3d = self._o3d
        V = o3d.utility.Vector3dVector
        out = []
        lidar = o3d.geometry.PointCloud(V(LIDAR.cols(frame.lidar, "x", "y", "z").astype(np.float64)))
        lidar.colors = V(scene_draw.point_colors(frame, color_mode).astype(np.float64) / 255.0)
        out.append(("lidar", lidar, POINT_SIZE_PX, False))
        if show_radar and len(frame.radar):
            radar = o3d.geometry.PointCloud(V(RADAR.cols(frame.radar, "x", "y", "z").astype(np.float64)))
            radar.colors = V(scene_draw.radar_colors(frame, color_mode).astype(np.float64) / 255.0)
            out.append(("radar", radar, RADAR_POINT_SIZE_PX, False))
        for i, bs in enumerate([BoxSet(scene_draw.ego_box_in_lidar(frame), colormap.EGO_COLOR), *box_sets]):
            if not len(bs.boxes):
                continue
            pts, idx = box_lineset_arrays(bs.boxes)
            ls = o3d.geometry.LineSet(V(pts), o3d.utility.Vector2iVector(idx.astype(np.int32)))
            ls.colors = V(np.tile(np.array(bs.color, np.float64) / 255.0, (len(idx), 1)))
            out.append((f"boxes{i}", ls, LINE_WIDTH_PX, True))
        return out

    def render(
        self, frame: Frame, box_sets: list[BoxSet], camera: Camera | None = None,
        color_mode: ColorMode = ColorMode.HEIGHT, show_radar: bool = True,
    ) -> np.ndarray:
        """(height, width, 3) uint8 RGB of the frame's points and boxes seen from `camera`."""
        camera = camera or chase_camera(frame, self.width, self.height)
        if (camera.width, camera.height) != (self.width, self.height):
            raise ValueError(f"camera is {camera.width}x{camera.height} but the renderer {self.width}x{self.height}")
        geoms = self._geometries(frame, box_sets, color_mode, show_radar)
        if self.backend is Backend.FILAMENT:
            return self._render_filament(geoms, camera)
        return self._render_legacy(geoms, camera)

    def _render_filament(self, geoms, camera: Camera) -> np.ndarray:
        rendering = self._o3d.visualization.rendering
        scene = self._r.scene
        scene.clear_geometry()
        for name, g, size, is_line in geoms:
            m = rendering.MaterialRecord()
            if is_line:
                m.shader = "unlitLine"
                m.line_width = size
            else:
                m.shader = "defaultUnlit"
                m.point_size = size
            scene.add_geometry(name, g, m)
        self._r.setup_camera(camera.intrinsic, camera.extrinsic, camera.width, camera.height)
        return np.asarray(self._r.render_to_image()).copy()

    def _render_legacy(self, geoms, camera: Camera) -> np.ndarray:
        o3d = self._o3d
        v = self._vis
        v.clear_geometries()
        for _, g, _, _ in geoms:
            v.add_geometry(g, reset_bounding_box=True)
        params = o3d.camera.PinholeCameraParameters()
        k = camera.intrinsic
        params.intrinsic = o3d.camera.PinholeCameraIntrinsic(camera.width, camera.height, k[0, 0], k[1, 1], k[0, 2] - 0.5, k[1, 2] - 0.5)
        params.extrinsic = camera.extrinsic
        v.get_view_control().convert_from_pinhole_camera_parameters(params, allow_arbitrary=True)
        v.poll_events()
        v.update_renderer()
        img = np.asarray(v.capture_screen_float_buffer(do_render=True))
        return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)

    def close(self) -> None:
        """Legacy windows are destroyed; Filament renderers are kept (see `get_renderer`)."""
        if self.backend is Backend.LEGACY_EGL:
            self._vis.destroy_window()


_RENDERERS: dict[tuple[int, int, Backend], OffscreenRenderer] = {}


def get_renderer(width: int = DEFAULT_SIZE[0], height: int = DEFAULT_SIZE[1], backend: Backend | None = None) -> OffscreenRenderer:
    """The process's renderer of this size. Open3D's Filament engine is one per process and destroying a
    second OffscreenRenderer aborts the process, so renderers are created once and never destroyed."""
    backend = backend or probe_backends().require()
    key = (width, height, backend)
    if key not in _RENDERERS:
        if _RENDERERS:
            # A second Filament renderer cannot be destroyed cleanly: the process would abort at exit
            # (after all its work, with exit code 134). Say so now instead.
            raise OffscreenUnavailable(f"this process already renders at {next(iter(_RENDERERS))[:2]}; one "
                                       f"offscreen size per process, not also {width}x{height}")
        _RENDERERS[key] = OffscreenRenderer(width, height, backend)
    return _RENDERERS[key]
