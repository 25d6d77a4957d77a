"""Root translation (world frame, Y up, metres): foot contact, the camera's closed-form root and
the floor, on known cases."""

from __future__ import annotations

import numpy as np
import torch
from planted import planted_walk as _walk

from diffcap.body.skeleton import forward_kinematics
from diffcap.data.procedural import procedural_walk
from diffcap.data.synthesize import synthesize_recording
from diffcap.inference.translation import RootTracker, TranslationConfig, camera_root

SLIDING = TranslationConfig(pull=0.05)


def test_foot_contact_follows_a_planted_walk_without_camera():
    seq, joints, rel = _walk()
    trans = RootTracker(use_camera=False).run(rel)
    gt = joints[:, 0] - joints[:1, 0]
    travelled = float((gt[1:, [0, 2]] - gt[:-1, [0, 2]]).norm(dim=-1).sum())
    err = (trans[:, [0, 2]] - trans[:1, [0, 2]] - gt[:, [0, 2]]).norm(dim=-1)
    assert travelled > 2.0  # metres: a real walk
    assert float(err[-1]) < 0.05 * travelled  # soft contact drifts under 5 % of the distance
    zero = gt[:, [0, 2]].norm(dim=-1)  # what a still root would score
    assert float(err.mean()) < 0.1 * float(zero.mean())


def test_floor_puts_the_lowest_foot_joint_at_sole_height():
    _, _, rel = _walk(2.0)
    cfg = TranslationConfig(sole_m=0.03)
    trans = RootTracker(use_camera=False, config=cfg).run(rel)
    feet_y = (rel + trans[:, None])[:, [7, 8, 10, 11], 1].min(-1).values
    assert torch.allclose(feet_y, torch.full_like(feet_y, 0.03), atol=1e-5)


def test_camera_root_recovers_the_exact_root_from_perfect_keypoints():
    rng = np.random.default_rng(0)
    rel = rng.normal(0, 0.4, (24, 3))
    t = np.array([0.3, -0.2, 3.5])  # camera frame, metres
    X = rel + t
    from diffcap.inference.translation import _JOINT

    uv = X[_JOINT, :2] / X[_JOINT, 2:]
    est = camera_root(rel, uv, np.ones(12))
    assert np.allclose(est, t, atol=1e-9)


def _seen_walk():
    """A clean camera's Recording of a 4 s walk, its true pelvis path (world, metres) and its
    true joints relative to the pelvis (world axes)."""
    rec = synthesize_recording(procedural_walk(seconds=4.0, seed=4), "oracle", seed=3)
    gt = torch.from_numpy(rec.gt_trans).float()
    _, gt_joints = forward_kinematics(torch.from_numpy(rec.gt_local_rot).float(),
                                      torch.from_numpy(rec.rest_offsets).float(), gt)
    return rec, gt, gt_joints - gt_joints[:, :1]


def test_tracker_with_a_clean_camera_lands_on_the_true_world_position():
    rec, gt, gt_rel = _seen_walk()
    # This walk's feet slide 14 mm a frame: a track drifting 0.8 m/s needs RobustCap's pull of
    # 0.05 (the default 0.02 is chosen for the learned tracker's 0.07 m/s: docs/translation.md).
    tr = RootTracker(rec.K, rec.cam_R, rec.cam_t, use_camera=True, config=SLIDING)
    # Per frame, the camera alone (clean keypoints, true pose) puts the root within a few cm.
    cam = [tr._camera_estimate(gt_rel[t].double().numpy(), rec.kp2d[t]) for t in range(rec.num_frames)]
    ok = [t for t, c in enumerate(cam) if c is not None]
    assert len(ok) > 0.8 * rec.num_frames  # clean: confident nearly all the time
    cam_err = np.linalg.norm(np.stack([cam[t] for t in ok]) - gt[ok].numpy(), axis=-1)
    assert np.median(cam_err) < 0.05
    # Tracked: the start is the camera's world position (no alignment), and the pull keeps the
    # horizontal error bounded even though this walk's feet slide (14 mm a frame).
    trans = tr.run(gt_rel, rec.kp2d)
    err = (trans[:, [0, 2]] - gt[:, [0, 2]]).norm(dim=-1)
    assert float(err[0]) < 0.05 and float(err.max()) < 0.6


def test_stream_and_offline_translation_agree_when_the_camera_is_not_used():
    _, _, rel = _walk(2.0)
    a = RootTracker(use_camera=False).run(rel)
    tr = RootTracker(use_camera=False)
    b = torch.cat([tr.run(rel[:50]), tr.run(rel[50:77]), tr.run(rel[77:])])
    assert torch.allclose(a, b)


def test_first_camera_fix_after_a_blind_start_anchors_without_a_jump():
    rec, gt, gt_rel = _seen_walk()
    kp = rec.kp2d.copy()
    kp[:40] = 0.0  # the camera misses the first 40 frames
    trans = RootTracker(rec.K, rec.cam_R, rec.cam_t, use_camera=True, config=SLIDING).run(gt_rel, kp)
    steps = (trans[1:, [0, 2]] - trans[:-1, [0, 2]]).norm(dim=-1)
    assert float(steps.max()) < 0.1  # metres per frame: no jump at frame 40
    # Relative to its start the track follows the truth (first frame aligned) better than foot
    # contact alone (this walk's feet slide, so contact alone drifts).
    def err(tr):
        return ((tr - tr[:1]) - (gt - gt[:1]))[:, [0, 2]].norm(dim=-1).mean()

    blind = RootTracker(use_camera=False).run(gt_rel)
    assert float(err(trans)) < 0.7 * float(err(blind))
    # With the camera seeing the first frame the track is in the camera's world (absolute).
    absolute = RootTracker(rec.K, rec.cam_R, rec.cam_t, use_camera=True).run(gt_rel, rec.kp2d)
    assert float((absolute[0, [0, 2]] - gt[0, [0, 2]]).norm()) < 0.05


def test_jittery_keypoints_give_no_camera_fix_and_chunks_agree():
    """A detector with frame-to-frame noise (sigma 0.01 on the Z = 1 plane, a few cm at the
    subject) must not drag the root: its frames give no camera fix, while the same walk's clean
    keypoints fix nearly every frame; fed in chunks, the jitter history carries over."""
    rec, gt, gt_rel = _seen_walk()
    clean = RootTracker(rec.K, rec.cam_R, rec.cam_t, use_camera=True)
    clean.run(gt_rel, rec.kp2d)
    assert clean.camera_frames > 0.8 * rec.num_frames
    rng = np.random.default_rng(0)
    kp = rec.kp2d.copy()
    kp[..., :2] += rng.normal(0, 0.01 * rec.K[0, 0], kp[..., :2].shape)
    noisy = RootTracker(rec.K, rec.cam_R, rec.cam_t, use_camera=True)
    a = noisy.run(gt_rel, kp)
    assert noisy.camera_frames < 0.05 * rec.num_frames
    chunked = RootTracker(rec.K, rec.cam_R, rec.cam_t, use_camera=True)
    b = torch.cat([chunked.run(gt_rel[s:s + 37], kp[s:s + 37]) for s in range(0, rec.num_frames, 37)])
    assert torch.allclose(a, b, atol=1e-5) and chunked.camera_frames == noisy.camera_frames


def test_someone_else_detected_does_not_drag_the_root():
    """A wrong-person stretch (the detection taken by someone else for half the clip): the
    pose-fit and distance gates refuse those fixes, so the track stays near the camera-free
    one, where RobustCap's rule (pull 0.05, snap beyond 1 m, every fix) follows the stranger.
    The planted walk (its root moves so the standing foot stays put), heuristic tracker."""
    from dataclasses import replace

    seq, joints, rel = _walk(4.0)
    rec = synthesize_recording(replace(seq, trans=joints[:, 0]), "wrong-person:0.5", seed=5)
    assert rec.meta["detector"]["wrong_person_frames"] > 0.4 * rec.num_frames
    gt = torch.from_numpy(rec.gt_trans).float()

    def err(config, use_camera=True):
        p = RootTracker(rec.K, rec.cam_R, rec.cam_t, use_camera=use_camera, config=config).run(rel, rec.kp2d)
        return float(((p - p[:1]) - (gt - gt[:1])).norm(dim=-1).mean())  # metres

    robustcap = TranslationConfig(pull=0.05, reset_m=1.0, gate_m=float("inf"), max_fit_m=float("inf"))
    blind, ours, theirs = err(None, use_camera=False), err(None), err(robustcap)
    assert ours < blind + 0.1 and theirs > ours + 0.2, (blind, ours, theirs)
