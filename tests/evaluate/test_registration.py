"""The registration experiment's frames and its translation error (paper eq. 5, measured at the car)."""

from __future__ import annotations

import numpy as np

from model_core.evaluate.completion import RegistrationConfig, simulate_pair, translation_error_at
from model_core.geometry.transforms import rigid, rotation_z


def test_the_true_motion_carries_the_car_from_the_second_frame_to_the_first():
    # what the translation error's origin must be: the transforms act on frame-2 coordinates
    for seed in range(3):
        _p1, box1, _p2, box2, T_gt, _rng = simulate_pair(seed, RegistrationConfig())
        np.testing.assert_allclose(T_gt[:3, :3] @ box2.center + T_gt[:3, 3], box1.center, atol=1e-9)
        assert np.linalg.norm(box1.center - box2.center) > 0.3  # so the choice of origin matters


def test_the_translation_error_is_how_far_the_estimate_puts_the_car_from_where_it_is():
    _p1, box1, _p2, box2, T_gt, _rng = simulate_pair(1, RegistrationConfig())
    # exact at the car, turned 3 degrees about it: no error at the car (box2.center), a spurious one at box1.center
    about_car = rigid(np.eye(3), box2.center) @ rigid(rotation_z(np.radians(3.0)), np.zeros(3)) @ rigid(
        np.eye(3), -box2.center)
    T = T_gt @ about_car
    assert translation_error_at(T, T_gt, box2.center) < 1e-9
    spurious = np.linalg.norm(box1.center - box2.center) * 2 * np.sin(np.radians(1.5))
    np.testing.assert_allclose(translation_error_at(T, T_gt, box1.center), spurious, rtol=1e-6)
    shifted = T_gt.copy()
    shifted[:3, 3] += [0.03, -0.04, 0.0]  # a pure shift of 5 cm is 5 cm wherever it is measured
    for origin in (box1.center, box2.center, np.zeros(3)):
        np.testing.assert_allclose(translation_error_at(shifted, T_gt, origin), 0.05, atol=1e-12)


def test_the_experiment_measures_each_pair_at_the_car():
    from dataclasses import replace

    from model_core.evaluate.completion import BOX_NOISE, _noisy, evaluate_registration, icp

    cfg = RegistrationConfig(pairs=3)
    summary = evaluate_registration(None, [], cfg, seed_base=100)["summary"]["partial"]
    sc, sy, ss = BOX_NOISE["label"]
    cfg = replace(cfg, box_sigma_center=sc, box_sigma_yaw_deg=sy, box_sigma_size=ss)
    errors = []
    for i in range(3):  # the same pairs by hand (the boxes' noise is drawn first, as there)
        p1, box1, p2, box2, T_gt, rng = simulate_pair(100 + i, cfg)
        _noisy(box1, cfg, rng), _noisy(box2, cfg, rng)
        errors.append(translation_error_at(icp(p2, p1, cfg), T_gt, box2.center))
    np.testing.assert_allclose(summary["translation_cm"], np.mean(errors) * 100, rtol=1e-9)
