"""Realism checks of the simulated endoscopy video: feature-based motion estimation works on rich texture and
fails on smooth mucosa, and the robustness scores spread over a wide range."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from endocal import geometry
from endocal.camera import FovCircle, undistort_maps
from endocal.scores import brightness_score, texture_score
from endocal.sim.motion import passage_motion
from endocal.sim.presets import make_camera
from endocal.sim.render import EndoscopeRenderer
from endocal.sim.scene import build_scene, make_textures

GAP = 4  # frames between the two images of a pair (0.13 s at 30 fps)


def _relative_rotation_errors(camera, frames, T_world_camera) -> tuple[list[float], int]:
    """SIFT + ratio test + essential matrix (RANSAC) + recoverPose on undistorted frame pairs GAP apart: rotation
    errors (deg) of the successful pairs and the number of failures (too few matches/inliers or error > 5 deg)."""
    import cv2

    maps = undistort_maps(camera, 256)
    mask = maps.mask.astype(np.uint8)
    sift = cv2.SIFT_create()
    feats = [sift.detectAndCompute(cv2.cvtColor(maps.apply(f), cv2.COLOR_BGR2GRAY), mask) for f in frames]
    errors, failures = [], 0
    for a in range(len(frames) - 1):
        (kp1, d1), (kp2, d2) = feats[a], feats[a + 1]
        if d1 is None or d2 is None or len(kp1) < 8 or len(kp2) < 8:
            failures += 1
            continue
        pairs = [m for m in cv2.BFMatcher().knnMatch(d1, d2, k=2) if len(m) == 2]
        good = [m for m, n in pairs if m.distance < 0.75 * n.distance]
        if len(good) < 15:
            failures += 1
            continue
        p1 = np.float32([kp1[m.queryIdx].pt for m in good])
        p2 = np.float32([kp2[m.trainIdx].pt for m in good])
        try:
            E, inliers = cv2.findEssentialMat(p1, p2, maps.K_out, cv2.RANSAC, 0.999, 1.0)
        except cv2.error:
            failures += 1
            continue
        if E is None or E.shape != (3, 3):
            failures += 1
            continue
        n_in, R_b_a, _, _ = cv2.recoverPose(E, p1, p2, maps.K_out, mask=inliers)
        R_a_b = geometry.relative(T_world_camera[a], T_world_camera[a + 1])[:3, :3]
        error = float(np.rad2deg(geometry.geodesic_angle(R_b_a.T, R_a_b)))
        if n_in < 15 or error > 5.0:
            failures += 1
        else:
            errors.append(error)
    return errors, failures


@pytest.fixture(scope="module")
def controlled():
    """One scene and one motion, rendered twice: all walls rich, then all walls smooth (same geometry)."""
    rng = np.random.default_rng(3)
    camera = make_camera("pinhole", 256, rng)
    scene = build_scene(rng, length_mm=60.0, textures=make_textures(rng))
    motion = passage_motion(rng, scene, 3.0)
    T = motion.pose(np.arange(0, 18 * GAP, GAP) / 30.0)
    out = {}
    for name, level in (("rich", 1.0), ("smooth", 0.0)):
        variant = dataclasses.replace(scene, richness=np.full_like(scene.richness, level))
        renderer = EndoscopeRenderer(camera)
        out[name] = [renderer.render(variant, T_i, np.random.default_rng(i)).image for i, T_i in enumerate(T)]
    return camera, T, out


def test_feature_motion_works_on_rich_and_fails_on_smooth_texture(controlled):
    camera, T, frames = controlled
    rich_errors, rich_failures = _relative_rotation_errors(camera, frames["rich"], T)
    smooth_errors, smooth_failures = _relative_rotation_errors(camera, frames["smooth"], T)
    pairs = len(T) - 1
    assert rich_failures <= 0.25 * pairs
    assert 0.05 < np.median(rich_errors) < 1.5
    assert smooth_failures > 0.5 * pairs


def test_texture_score_separates_rich_from_smooth(controlled):
    camera, _, frames = controlled
    fov = camera.fov
    mask = FovCircle(fov.cx, fov.cy, fov.radius - 3).mask(camera.width, camera.height)
    rich = np.mean([texture_score(f, mask) for f in frames["rich"]])
    smooth = np.mean([texture_score(f, mask) for f in frames["smooth"]])
    assert rich > 2.0 * smooth


def test_scores_spread_across_natural_scenes():
    """Across frames of several natural scenes the texture score's top-quartile mean is > 1.6x its bottom-quartile
    mean and brightness's > 1.4x (measured on the demo preset: see docs/artifacts.md, truth.json)."""
    rng = np.random.default_rng(8)
    camera = make_camera("pinhole", 160, rng)
    textures = make_textures(rng)
    fov = camera.fov
    mask = FovCircle(fov.cx, fov.cy, fov.radius - 3).mask(camera.width, camera.height)
    texture, brightness, rich = [], [], []
    for _ in range(3):
        scene = build_scene(rng, length_mm=55.0, textures=textures)
        motion = passage_motion(rng, scene, 8.0)
        renderer = EndoscopeRenderer(camera)
        light = np.exp(rng.normal(0, 0.45, 16))
        for k, t in enumerate(np.linspace(0, 8.0, 16)):
            frame = renderer.render(scene, motion.pose(t)[0], rng, light=float(light[k]))
            texture.append(texture_score(frame.image, mask))
            brightness.append(brightness_score(frame.image, mask))
            rich.append(frame.rich_label[renderer.in_fov].mean())

    def quartile_ratio(x):
        x = np.asarray(x)
        return x[x >= np.percentile(x, 75)].mean() / x[x <= np.percentile(x, 25)].mean()

    assert quartile_ratio(texture) > 1.6
    assert quartile_ratio(brightness) > 1.4
    # The per-pixel richness label is what drives the texture score.
    assert np.corrcoef(texture, rich)[0, 1] > 0.4
