"""SAPIEN rendering: Vulkan driver selection, one scene and its cameras per process.

SAPIEN 3 renders through Vulkan and needs `descriptorBindingPartiallyBound`. With a working NVIDIA driver
the GPU is used; otherwise Mesa >= 25 lavapipe (CPU) is selected by pointing VK_ICD_FILENAMES at its ICD
file, which must happen before `import sapien`. Renderer keeps one scene and one camera per image size, so
only the first picture of a process pays the shader compilation (seconds).
"""

from __future__ import annotations

import ctypes.util
import functools
import os
import subprocess
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from iaao_twin.errors import UserError

REPO = Path(__file__).resolve().parents[1]
ICD_DIRS = (Path("/usr/share/vulkan/icd.d"), Path("/etc/vulkan/icd.d"), Path("/usr/local/share/vulkan/icd.d"))
# Places scripts/setup.sh (or a user) may have unpacked Mesa's lavapipe, first match wins.
LVP_CANDIDATES = (
    *(d / "lvp_icd.json" for d in ICD_DIRS),
    *(d / "lvp_icd.x86_64.json" for d in ICD_DIRS),
    REPO / ".cache" / "mesa" / "lvp_icd.json",
)
SETUP_HINT = ("run `bash scripts/setup.sh` as root (it installs libvulkan1 and Mesa >= 25 lavapipe, "
              "mesa-vulkan-drivers from bookworm-backports)")
# Camera entity frame in SAPIEN: x forward, y left, z up. Columns: the entity axes in the OpenGL camera frame
# (x right, y up, z backward).
R_GL_ENTITY = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]])


class RendererUnavailable(UserError):
    """SAPIEN could not open a Vulkan device. After this, SAPIEN can crash at interpreter exit, so the CLI
    leaves with os._exit (see cli_capture.run)."""


@dataclass
class VulkanChoice:
    icd: str | None  # VK_ICD_FILENAMES value, or None for the system default (GPU driver)
    reason: str


def nvidia_present() -> bool:
    """A working NVIDIA GPU: the device node and its Vulkan ICD both exist."""
    has_dev = Path("/dev/nvidia0").exists()
    has_icd = any((d / "nvidia_icd.json").is_file() for d in ICD_DIRS)
    return has_dev and has_icd


def choose_vulkan() -> VulkanChoice:
    """Decide which Vulkan driver SAPIEN will use (does not import sapien)."""
    if os.environ.get("VK_ICD_FILENAMES"):
        icd = os.environ["VK_ICD_FILENAMES"]
        return VulkanChoice(icd, f"VK_ICD_FILENAMES={icd} (set by the user)")
    if ctypes.util.find_library("vulkan") is None:
        raise UserError(f"the Vulkan loader libvulkan.so.1 is missing, so SAPIEN cannot render; {SETUP_HINT}")
    if nvidia_present():
        return VulkanChoice(None, "NVIDIA GPU driver")
    for cand in LVP_CANDIDATES:
        if cand.is_file():
            return VulkanChoice(str(cand), "no GPU driver found: Mesa lavapipe (CPU)")
    raise UserError("no Vulkan renderer: no NVIDIA GPU driver (/dev/nvidia0 + nvidia_icd.json) and no Mesa "
                    f"lavapipe ICD (lvp_icd.json in {ICD_DIRS[0]}); {SETUP_HINT}")


def _mesa_version() -> str | None:
    try:
        out = subprocess.run(["dpkg-query", "-W", "-f=${Version}", "mesa-vulkan-drivers"],
                             capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None


@functools.lru_cache(maxsize=1)
def import_sapien():
    """Select the Vulkan driver, then import sapien (once per process). Returns (sapien, VulkanChoice)."""
    # The Vulkan loader reads VK_ICD_FILENAMES when sapien initialises its device, so the choice must be
    # made before the first `import sapien` of the process.
    choice = choose_vulkan()
    if choice.icd is not None:
        os.environ["VK_ICD_FILENAMES"] = choice.icd
    import sapien

    return sapien, choice


@dataclass
class View:
    """One rendered view.

    rgb : (H, W, 3) uint8, background filled with Renderer.background.
    depth : (H, W) float32 depth along the viewing axis in world units, 0 where nothing was hit.
    position : (H, W, 4) float32 SAPIEN Position buffer: xyz in the OpenGL camera frame (valid where mask).
    entity_id : (H, W) uint32 SAPIEN entity id per pixel, 0 = background.
    """

    rgb: np.ndarray
    depth: np.ndarray
    position: np.ndarray
    entity_id: np.ndarray

    @property
    def points_cam_gl(self) -> np.ndarray:
        """(H, W, 3) float32 surface points in the OpenGL camera frame, 0 where nothing was hit."""
        return np.where(self.mask[..., None], self.position[..., :3], np.float32(0))

    @property
    def mask(self) -> np.ndarray:
        """(H, W) bool: the object is visible."""
        return self.entity_id > 0


class Renderer:
    """One SAPIEN scene with lights; load an articulation, place cameras, render views."""

    def __init__(self, background=(255, 255, 255)):
        sapien, self.vulkan = import_sapien()
        self._sapien = sapien
        try:
            self.scene = sapien.Scene()
        except Exception as e:  # RuntimeError "failed to find a rendering device" and similar
            raise RendererUnavailable(f"SAPIEN found no usable Vulkan device ({str(e).splitlines()[0]}) with "
                            f"{self.vulkan.reason}; SAPIEN 3 needs an NVIDIA driver or Mesa >= 25 lavapipe "
                            f"(installed Mesa: {_mesa_version() or 'none'}): {SETUP_HINT}") from e
        self.scene.set_ambient_light([0.35, 0.35, 0.35])
        self.scene.add_directional_light([0.4, 0.6, -1.0], [0.7, 0.7, 0.7])
        self.scene.add_directional_light([-0.5, -0.3, -0.6], [0.35, 0.35, 0.35])
        self.scene.add_directional_light([0.0, 0.0, 1.0], [0.15, 0.15, 0.15])  # fill from below
        self.background = np.asarray(background, dtype=np.uint8)
        self.articulation = None
        self._cameras: dict[tuple[int, int], object] = {}
        self.device_name = self.vulkan.reason

    def load(self, urdf_path: Path):
        """Replace the scene's articulation by the URDF's (root fixed at the world origin)."""
        if self.articulation is not None:
            self.scene.remove_articulation(self.articulation)
            self.articulation = None
        loader = self.scene.create_urdf_loader()
        loader.fix_root_link = True
        try:
            art = loader.load(str(urdf_path))
        except Exception as e:
            raise UserError(f"SAPIEN cannot load {urdf_path} ({str(e).splitlines()[0] if str(e) else e}); "
                            "fix the URDF") from e
        if art is None:
            raise UserError(f"SAPIEN loaded nothing from {urdf_path}; check its links and joints")
        self.articulation = art
        return art

    def set_state(self, qpos: np.ndarray, T_world_root: np.ndarray) -> None:
        """Set joint values (SAPIEN active-joint order) and the root pose; link poses update at once."""
        art = self.articulation
        art.set_root_pose(self._sapien.Pose(np.asarray(T_world_root, dtype=np.float32)))
        art.set_qpos(np.asarray(qpos, dtype=np.float32))

    def link_poses(self) -> dict[str, np.ndarray]:
        """World pose (4, 4) float64 of every link, by link name."""
        return {ln.name: np.asarray(ln.entity_pose.to_transformation_matrix(), dtype=np.float64)
                for ln in self.articulation.get_links()}

    def link_entity_ids(self) -> dict[str, int]:
        """SAPIEN per-scene entity id of every link (what the Segmentation buffer holds)."""
        return {ln.name: int(ln.entity.per_scene_id) for ln in self.articulation.get_links()}

    def camera(self, width: int, height: int, fovy_rad: float, near: float, far: float):
        key = (int(width), int(height))
        cam = self._cameras.get(key)
        if cam is None:
            cam = self.scene.add_camera(f"cam_{width}x{height}", width, height, fovy_rad, near, far)
            self._cameras[key] = cam
        cam.set_fovy(fovy_rad, compute_x=True)
        cam.set_near(near)
        cam.set_far(far)
        return cam

    def render(self, cam, T_world_cam_gl: np.ndarray) -> View:
        """Render one view from the camera-to-world pose (OpenGL frame)."""
        T = np.asarray(T_world_cam_gl, dtype=np.float64)
        T_world_entity = np.eye(4)
        T_world_entity[:3, :3] = T[:3, :3] @ R_GL_ENTITY
        T_world_entity[:3, 3] = T[:3, 3]
        cam.entity.set_pose(self._sapien.Pose(T_world_entity.astype(np.float32)))
        self.scene.update_render()
        cam.take_picture()
        color = cam.get_picture("Color")  # (H, W, 4) float32 in [0, 1]
        pos = cam.get_picture("Position")  # (H, W, 4) float32, xyz in the GL camera frame, w < 1 on hits
        seg = cam.get_picture("Segmentation")  # (H, W, 4) uint32, [..., 1] = entity id
        entity = seg[..., 1].astype(np.uint32)
        hit = (pos[..., 3] < 1) & (entity > 0)
        rgb = np.clip(color[..., :3] * 255.0 + 0.5, 0, 255).astype(np.uint8)
        rgb[~hit] = self.background
        depth = np.where(hit, -pos[..., 2], np.float32(0))
        entity[~hit] = 0
        return View(rgb, depth, pos, entity)


@functools.lru_cache(maxsize=1)
def shared_renderer() -> Renderer:
    """The process's one Renderer (created on first use: loads the Vulkan driver)."""
    return Renderer()
