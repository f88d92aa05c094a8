"""Realism of the simulated sinus endoscopy video against the real figures (endocal.realism.REAL): colour, shadow,
glints, feature matching that mostly fails as on real frames, and vessels where the richness truth says so."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from endocal.camera import FovCircle, undistort_maps
from endocal.realism import realism_figures
from endocal.scores import texture_score
from endocal.sim.motion import image_motion_px, sinus_motion
from endocal.sim.nasal import build_nasal_scene
from endocal.sim.presets import make_camera
from endocal.sim.render import EndoscopeRenderer
from endocal.sim.scene import make_textures


@pytest.fixture(scope="module")
def rendered():
    """Four short sequences (left pre-op, right post-op, twice) of 12 consecutive frames at 30 fps, 256 px (the demo
    preset's size): one scene alone is too particular (one looks into a shadowed meatus, one at a vessel-rich wall)."""
    rng = np.random.default_rng(3)
    camera = make_camera("pinhole", 256, rng)
    textures = make_textures(rng, atlas_px=384)
    sequences, scenes = [], []
    for side, phase in (("left", "pre"), ("right", "post")) * 2:
        scene = build_nasal_scene(rng, side, phase, textures=textures)
        motion = sinus_motion(rng, scene, 3.0)
        renderer = EndoscopeRenderer(camera)
        frames = []
        for t in 0.5 + np.arange(12) / 30.0:
            before, after = motion.pose(np.array([t - 0.01, t + 0.01]))
            frames.append(renderer.render(scene, motion.pose(t)[0], rng,
                                          blur_px=image_motion_px(camera.K, before, after, 10.0)))
        sequences.append(frames)
        scenes.append((scene, motion))
    return camera, sequences, scenes


def test_frames_look_like_real_sinus_endoscopy(rendered):
    camera, sequences, _ = rendered
    maps = undistort_maps(camera, 160)
    fig = realism_figures([np.stack([maps.apply(f.image) for f in frames]) for frames in sequences], maps.mask,
                          rgb=False)
    assert 1.4 < fig.red_green < 1.85  # salmon-red mucosa (real: 1.6)
    assert 0.02 < fig.dark_share < 0.35  # shadowed crevices (real: 12.5 %)
    assert fig.glint_frames > 0.2  # glints or saturated near tissue in many frames (real: 72 %)
    assert fig.pairs_below_15 > 0.6  # SIFT mostly fails on consecutive pairs (real: 97 %)
    assert 15 < fig.texture_p50 < 40 and fig.keypoints_p50 < 40  # real: 30.6 and 14


def test_field_of_view_and_lumen(rendered):
    camera, sequences, _ = rendered
    edge = camera.unproject(np.array([[camera.fov.cx + camera.fov.radius, camera.fov.cy]]))[0]
    assert 70 < 2 * np.rad2deg(np.arctan2(np.hypot(edge[0], edge[1]), edge[2])) < 90
    # Close, oblique views: the wall straight ahead is within 25 mm in most frames (no lumen down the axis).
    c = (camera.height // 2, camera.width // 2)
    ahead = [f.depth[c[0] - 5:c[0] + 5, c[1] - 5:c[1] + 5].mean() for frames in sequences for f in frames]
    assert np.mean(np.asarray(ahead) < 25.0) > 0.6


def test_texture_follows_the_vessel_richness(rendered):
    camera, _, scenes = rendered
    scene, motion = scenes[0]
    fov = camera.fov
    mask = FovCircle(fov.cx, fov.cy, fov.radius - 3).mask(camera.width, camera.height)
    scores, gray = {}, {}
    for name, level in (("rich", 1.0), ("poor", 0.0)):
        variant = dataclasses.replace(scene, richness=np.full_like(scene.richness, level))
        renderer = EndoscopeRenderer(camera)
        frames = [renderer.render(variant, T, np.random.default_rng(0), noise=False).image
                  for T in motion.pose(np.linspace(0.5, 2.5, 6))]
        scores[name] = np.mean([texture_score(f, mask) for f in frames])
        gray[name] = np.mean([f[mask].mean() for f in frames])
    # Faint vessel networks (as on real mucosa): more edges and more absorbed light where the walls are rich.
    assert scores["rich"] > 1.01 * scores["poor"]
    assert gray["rich"] < gray["poor"]
