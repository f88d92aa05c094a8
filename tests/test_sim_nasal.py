"""The nasal-cavity scene family, sinus-endoscopy motion and lens events against their construction."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from endocal.sim.lens import LensState, lens_schedule
from endocal.sim.motion import sinus_motion
from endocal.sim.nasal import nasal_field, operated, sample_shape, voxelise_shape
from endocal.sim.scene import make_textures


@pytest.fixture(scope="module")
def textures():
    return make_textures(np.random.default_rng(0), atlas_px=128)


@pytest.fixture(scope="module")
def shape():
    return sample_shape(np.random.default_rng(4), 65.0)


def test_anatomy_of_one_side(shape):
    x = np.float64(0.5 * shape.length)
    at = lambda y, z: float(nasal_field(shape, x, np.float64(y), np.float64(z)))  # noqa: E731
    gap = shape.common_gap
    assert at(0.5 * gap, shape.it_height) > 1.0  # the common meatus between septum and inferior turbinate is open
    assert at(-1.0, 15.0) < 0  # beyond the septum
    it_centre = gap + shape.it_radii[0]
    assert at(it_centre, shape.it_height) < -2.0  # inside the inferior turbinate
    assert at(0.5 * gap, -1.0) < 0 and at(0.5 * gap, 0.5) > 0  # the nasal floor
    assert at(0.5 * gap, shape.height + 2.0) < 0  # the roof
    # The inferior meatus: open space under the turbinate, lateral to its lower edge.
    below = [at(it_centre + 1.0, z) for z in np.linspace(0.8, shape.it_height - shape.it_radii[1] - 0.3, 5)]
    assert max(below) > 0.3
    # It narrows toward the back: the upper cavity is open in the middle and closed at the choana.
    high = np.float64(0.75 * shape.height)
    assert at(0.5 * gap, high) > 0.5
    assert float(nasal_field(shape, np.float64(0.97 * shape.length), np.float64(0.5 * gap), high)) < 0


def test_post_operative_cavity_is_wider_and_the_turbinate_resected(shape):
    post = operated(shape, np.random.default_rng(1), "post")
    assert post.mt_extent[0] > shape.mt_extent[0] + 0.1 * shape.length and post.post
    x, y, z = np.meshgrid(np.linspace(0, shape.length, 60), np.linspace(-2, 40, 50), np.linspace(-2, 48, 50),
                          indexing="ij")
    assert np.mean(nasal_field(post, x, y, z) > 0) > 1.2 * np.mean(nasal_field(shape, x, y, z) > 0)
    # Where the anterior middle turbinate was, there is open space now.
    front = np.float64(0.5 * (shape.mt_extent[0] + post.mt_extent[0]))
    centre = shape.common_gap - 0.5 + 0.6 * shape.mt_radii[0]
    assert float(nasal_field(shape, front, np.float64(centre), np.float64(shape.mt_height))) < 0
    assert float(nasal_field(post, front, np.float64(centre), np.float64(shape.mt_height))) > 0


def test_right_side_is_the_mirror_image(shape, textures):
    left = voxelise_shape(np.random.default_rng(2), shape, "left", voxel_mm=1.0, textures=textures)
    right = voxelise_shape(np.random.default_rng(2), shape, "right", voxel_mm=1.0, textures=textures)
    points = left.main.points[::20] + np.array([0.0, 1.0, 0.5])
    mirrored = points * np.array([1.0, -1.0, 1.0])
    np.testing.assert_allclose(right.sample_field(mirrored), left.sample_field(points), atol=1e-4)
    np.testing.assert_allclose(right.main.points, left.main.points * np.array([1.0, -1.0, 1.0]), atol=1e-5)
    assert np.all(left.main.radius > 0.8)  # the path runs through open space


def test_sinus_motion_enters_explores_obliquely_and_withdraws(shape, textures):
    scene = voxelise_shape(np.random.default_rng(3), shape, "left", textures=textures)
    motion = sinus_motion(np.random.default_rng(5), scene, 6.0)
    T = motion.pose(np.linspace(0, 6.0, 181))
    x = T[:, 0, 3]
    assert x[0] < 0.35 * shape.length  # starts near the nostril
    assert x.max() > x[0] + 5.0 and x[-1] < x.max() - 2.0  # advances, then withdraws
    assert np.min(scene.sample_field(T[:, :3, 3])) > 0.8
    # The optic looks at the walls: 20-65 deg off the passage's direction for most of the time.
    nearest = np.argmin(np.linalg.norm(scene.main.points[None] - T[:, None, :3, 3], axis=2), axis=1)
    angle = np.rad2deg(np.arccos(np.clip(np.sum(T[:, :3, 2] * scene.main.tangents[nearest], 1), -1, 1)))
    assert 20 < np.median(angle) < 65


def test_lens_film_and_washout():
    rng = np.random.default_rng(0)
    image = np.random.default_rng(1).uniform(0, 0.5, (64, 64, 3)).astype(np.float32)
    film = np.zeros((64, 64), np.float32)
    film[:, :32] = 1.0
    seen = LensState(film=film).apply(image)
    np.testing.assert_array_equal(seen[:, 40:], image[:, 40:])  # the clear part of the lens is untouched
    assert seen[:, :24].std() < 0.3 * image[:, :24].std()  # the film blurs away the detail behind it
    assert LensState(washout=1.0).apply(image).mean() > 2 * image.mean()
    challenge = lens_schedule(rng, 90, 30.0, 64, challenge=True)
    assert sum(s is not None and s.film is not None for s in challenge) > 45
    calm = [lens_schedule(np.random.default_rng(k), 90, 30.0, 64, challenge=False) for k in range(10)]
    assert np.mean([s is not None for states in calm for s in states]) < 0.3


def test_shape_dimensions_vary_per_specimen():
    a, b = (sample_shape(np.random.default_rng(k), 70.0) for k in (0, 1))
    differing = [f.name for f in dataclasses.fields(a) if getattr(a, f.name) != getattr(b, f.name)]
    assert len(differing) >= 12
