"""Cameras and rigs: drlab's pinhole / orthographic model (`Camera.project`, `ray_directions`)
against Mitsuba's own sensors built from the same `Camera` (`mitsuba_objects.sensor_dict`), on
non-square images, both fov axes and turned poses (where a slip between the two models would
make the ray-cast passes and the Mitsuba-rendered ones frame the scene differently); and the
documented geometry of the orbit and hierarchical rigs."""

import math

import numpy as np
import pytest

from drlab.framework.render import backend
from drlab.framework.render.cameras import Camera, look_at
from drlab.framework.render.mitsuba_objects import sensor_dict
from drlab.framework.render.rigs import (
    LEGO_PIVOTS,
    PART_ORDER,
    HierarchicalRigConfig,
    hierarchical_rig,
    orbit_rig,
)

POSE = look_at((0.7, 0.4, 2.2), (0.1, -0.05, 0.0), up=(0.1, 1.0, 0.0))
CAMERAS = {
    "fov_x_wide": Camera("a", POSE, 50.0, 48, 30),
    "fov_y_wide": Camera("b", POSE, 35.0, 48, 30, fov_axis="y"),
    "fov_y_tall": Camera("c", POSE, 35.0, 24, 40, fov_axis="y"),
    "ortho_wide": Camera.orthographic("d", POSE, 0.8, 0.45, 40, 25),
}


def _mitsuba_rays(cam, uv):
    """Ray origins and unit directions (K, 3) of Mitsuba's sensor for `cam` at film positions
    uv (K, 2) in [0, 1] (x to the right, y down)."""
    mi = backend.mitsuba()
    sensor = mi.load_dict(sensor_dict(cam, 1))
    uv = uv.astype(np.float32)
    ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f(uv[:, 0], uv[:, 1]), mi.Point2f(0.5, 0.5))
    o = np.stack([np.asarray(ray.o[i]) for i in range(3)], -1)
    d = np.stack([np.asarray(ray.d[i]) for i in range(3)], -1)
    return o.astype(np.float64), d.astype(np.float64)


@pytest.mark.parametrize("name", list(CAMERAS))
def test_project_and_rays_agree_with_mitsubas_sensor(name):
    cam = CAMERAS[name]
    g = np.random.default_rng(0)
    uv = np.concatenate([g.uniform(0, 1, (30, 2)), [[0, 0], [1, 1], [0, 1], [0.5, 0.5]]])
    o, d = _mitsuba_rays(cam, uv)
    px = uv * [cam.width, cam.height]
    for depth in (1.5, 3.0):
        got = cam.project(o + depth * d)
        assert np.abs(got - px).max() < 2e-3, (name, np.abs(got - px).max())
    if not cam.is_orthographic:
        ours = cam.ray_directions(px[:, 0], px[:, 1])
        assert np.abs(ours - d).max() < 1e-5, name
        # Mitsuba starts its rays on the near plane: on the line from the centre along d
        assert np.abs(np.cross(o - cam.origin, d)).max() < 1e-5, name


def test_a_y_fov_spans_the_image_height():
    """fov_axis y: a point fov/2 above the axis projects to the top row, whatever the width."""
    for w, h in ((48, 30), (24, 40)):
        cam = Camera("y", look_at((0, 0, 2), (0, 0, 0)), 40.0, w, h, fov_axis="y")
        up = np.array([[0.0, 2 * math.tan(math.radians(20.0)), 0.0]])
        np.testing.assert_allclose(cam.project(up), [[w / 2, 0.0]], atol=1e-9)


def _azimuth_elevation(p):
    return math.atan2(p[2], p[0]), math.asin(p[1] / np.linalg.norm(p))


def test_orbit_rig_starts_at_the_front_and_steps_evenly():
    d, e = 2.5, math.radians(10.0)
    for n in (1, 3, 4):
        cams = orbit_rig(n, res=16, distance=d, elevation_deg=10.0)
        front = d * np.array([0, math.sin(e), math.cos(e)])
        np.testing.assert_allclose(cams[0].origin, front, atol=1e-12)
        azimuths = []
        for c in cams:
            np.testing.assert_allclose(np.linalg.norm(c.origin), d, rtol=1e-12)
            np.testing.assert_allclose(c.axis, -c.origin / d, atol=1e-12)  # at the origin
            a, el = _azimuth_elevation(c.origin)
            assert el == pytest.approx(e, abs=1e-12)
            azimuths.append(a)
        steps = np.diff(np.unwrap(azimuths))
        np.testing.assert_allclose(steps, 2 * math.pi / n, atol=1e-12)


def test_hierarchical_rig_geometry_and_its_jitter():
    """Parts look straight along -z at each pivot from part_distance in front of it; close-ups
    and full views sit at `distance` from the origin, front (+z), left (+x), right (-x), looking
    at it; with an rng every camera stays on its sphere and moves by at most the jitter in
    azimuth and elevation."""
    cfg = HierarchicalRigConfig()
    cams = hierarchical_rig(cfg=cfg)
    assert [c.name for c in cams[:4]] == [f"part_{p}" for p in PART_ORDER]
    for c, p in zip(cams[:4], PART_ORDER):
        pivot = np.asarray(LEGO_PIVOTS[p], np.float64)
        np.testing.assert_allclose(c.origin, pivot + [0, 0, cfg.part_distance], atol=1e-12)
        np.testing.assert_allclose(c.axis, [0, 0, -1], atol=1e-12)
        assert c.fov_deg == cfg.fov_part_deg and c.level == "part"
    nominal = {"front": math.pi / 2, "left": 0.0, "right": math.pi}
    for c in cams[4:]:
        side = c.name.split("_")[1]
        want = cfg.distance * np.array([math.cos(nominal[side]), 0, math.sin(nominal[side])])
        np.testing.assert_allclose(c.origin, want, atol=1e-12)
        np.testing.assert_allclose(c.axis, -want / cfg.distance, atol=1e-12)
        fov = cfg.fov_closeup_deg if c.level == "closeup" else cfg.fov_full_deg
        assert c.fov_deg == fov and c.name.startswith(c.level)
    jittered = hierarchical_rig(cfg=cfg, rng=np.random.default_rng(3))
    moved = 0.0
    for c, c0 in zip(jittered, cams):
        centre = c0.origin + c0.axis * (cfg.part_distance if c.level == "part" else cfg.distance)
        rel = c.origin - centre
        a, el = _azimuth_elevation(rel)
        a0, el0 = _azimuth_elevation(c0.origin - centre)
        da = (a - a0 + math.pi) % (2 * math.pi) - math.pi
        assert abs(da) <= cfg.jitter_azimuth + 1e-12 and abs(el - el0) <= cfg.jitter_elevation
        r0 = cfg.part_distance if c.level == "part" else cfg.distance
        assert np.linalg.norm(rel) == pytest.approx(r0, rel=1e-12)
        np.testing.assert_allclose(c.axis, -rel / r0, atol=1e-12)  # still at its target
        moved = max(moved, float(np.linalg.norm(c.origin - c0.origin)))
    assert moved > 0.05


def test_lights_that_follow_the_cameras_sit_alike_in_every_cameras_frame():
    """`turned_light_positions`: in every camera's own frame (R_i^T (position - pivot)) a light
    sits where it sits in the frame of the reference camera on +z looking at the pivot: one
    vector for every view of an elevated orbit, a side camera and a rolled one."""
    from drlab.framework.render.settings import PointLight, turned_light_positions

    pivot = np.array([0.2, -0.1, 0.3])
    lights = [PointLight((1.0, 1.5, 3.0)), PointLight((-2.0, 0.5, 1.0))]
    # an elevated orbit moved to look at the pivot, a side camera and a rolled one
    orbit = orbit_rig(5, res=8, elevation_deg=25.0)
    cams = [c.with_to_world(look_at(c.origin + pivot, pivot)) for c in orbit]
    cams += [Camera("side", look_at(pivot + [2.0, 0.3, 0.0], pivot), 40.0, 8, 8)]
    cams += [Camera("rolled", look_at(pivot + [0.5, 1.0, 1.5], pivot, up=(1, 1, 0)), 40.0, 8, 8)]
    ref = look_at(pivot + [0, 0, 1.0], pivot)[:3, :3]
    want = np.array([np.asarray(l.position) - pivot for l in lights]) @ ref  # ref^T (p - c)
    pos = turned_light_positions(lights, cams, pivot)
    for i, c in enumerate(cams):
        R = np.asarray(c.to_world)[:3, :3]
        np.testing.assert_allclose((pos[i] - pivot) @ R, want, atol=1e-12, err_msg=c.name)
    # the reference camera itself sees the lights where they are given
    front = Camera("front", look_at(pivot + [0, 0, 2.5], pivot), 40.0, 8, 8)
    got = turned_light_positions(lights, [front], pivot)[0]
    np.testing.assert_allclose(got, [l.position for l in lights], atol=1e-12)


def test_a_scenes_jittered_rigs_follow_its_seed_and_the_step():
    """`HierarchicalFaceScene.jittered(step)`: the same (seed, step) gives the same rig in any
    scene; another step or another scene seed another one (a sweep over seeds must not see
    one jitter sequence); without jitter the fixed rig."""
    from drlab.framework.faces.builtin import builtin_face
    from drlab.scenes.hierarchical_face import HierarchicalFaceConfig, HierarchicalFaceScene

    fm = builtin_face(10)

    def scene(**kw):
        cfg = HierarchicalFaceConfig(8, 8, 8, **kw)
        return HierarchicalFaceScene(fm.faces, fm.n_vertices, fm.pivots, cfg)

    def poses(cams):
        return np.stack([c.to_world for c in cams])

    a, b, other = scene(seed=0), scene(seed=0), scene(seed=1)
    np.testing.assert_array_equal(poses(a.jittered(3)), poses(b.jittered(3)))
    assert not np.allclose(poses(a.jittered(3)), poses(a.jittered(4)))
    assert not np.allclose(poses(a.jittered(3)), poses(other.jittered(3)))
    fixed = scene(jitter=False)
    np.testing.assert_array_equal(poses(fixed.jittered(3)), poses(hierarchical_rig(fm.pivots)))


def test_every_views_primal_and_gradient_seeds_are_distinct():
    """`view_seed(s, v)` and its gradient seed (+ 1) are 2 V distinct numbers for the V views of
    a step (views sharing a random stream would correlate their estimates), for steps near 0,
    large and negative, and below Mitsuba's 32-bit limit."""
    from drlab.framework.render.mask_gradient import SEED_MOD, view_seed

    for step in (0, 1, 12345, 2**40 + 3, -7):
        seeds = [view_seed(step, v) + d for v in range(10) for d in (0, 1)]
        assert len(set(seeds)) == 20 and all(0 <= s <= SEED_MOD for s in seeds), step
