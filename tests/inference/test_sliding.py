"""The sliding windows' cross-fade on known values: positions blend linearly with the paper's
weights, rotations by sign-checked quaternion lerp, and the stream's one-window-at-a-time
fader gives the offline merge's frames."""

import math

import pytest
import torch

from diffcap.geometry import axis_rotation, matrix_to_quat, quat_lerp_sign_checked, quat_to_matrix
from diffcap.inference.sliding import CrossFader, blend_weights, cross_fade, window_ends


def _windows(n: int, window: int, stride: int, value):
    ends = window_ends(n, window, stride)
    return torch.stack([value(k, window) for k in range(len(ends))]), ends


def test_positions_blend_linearly_between_the_windows_that_overlap():
    """Window k says ``k`` for every frame (metres): a frame seen by windows k and k + 1 is
    ``k + c`` with ``c`` the new window's weight 1/S .. 1; the first window's own frames are 0."""
    n, window, stride = 150, 60, 30
    wins, ends = _windows(n, window, stride, lambda k, w: torch.full((w, 3), float(k)))
    out = cross_fade(wins, ends, n, stride)
    assert out.shape == (n, 3)
    torch.testing.assert_close(out[:30, 0], torch.zeros(30))
    c = blend_weights(stride)
    for k in range(len(ends) - 1):  # frames [end_k - S, end_k) are blended into window k + 1
        lo = ends[k] - stride
        torch.testing.assert_close(out[lo : ends[k], 0], k + c)
    torch.testing.assert_close(out[-1], torch.full((3,), float(len(ends) - 1)))


def test_rotations_blend_between_the_windows_angles():
    """Window k turns every joint by 10k degrees about Y: a blended frame's angle lies between
    its two windows', rising through the overlap, and is exact at the ends of the blend."""
    n, window, stride = 120, 60, 30

    def turn(k, w):
        return axis_rotation("Y", torch.tensor(math.radians(10.0 * k))).expand(w, 2, 3, 3)

    wins, ends = _windows(n, window, stride, turn)
    out = cross_fade(wins, ends, n, stride, rotations=True)
    angle = torch.rad2deg(torch.atan2(out[:, 0, 0, 2], out[:, 0, 0, 0]))
    assert torch.allclose(angle[:30], torch.zeros(30), atol=1e-4)
    blended = angle[30:60]
    assert bool((blended[1:] > blended[:-1]).all()) and 0.0 < float(blended[0]) < 10.0
    torch.testing.assert_close(blended[-1], torch.tensor(10.0), atol=1e-4, rtol=0)
    assert torch.allclose(out @ out.transpose(-1, -2), torch.eye(3).expand_as(out), atol=1e-5)


def test_the_streams_fader_gives_the_offline_merge_at_a_live_stride():
    """A stream pushes each 60-frame window as it comes (stride 5: only the last 10 frames are
    used); the frames it returns, in order, are the offline merge's, for rotations too."""
    n, window, stride = 97, 60, 5
    gen = torch.Generator().manual_seed(0)
    angles = torch.rand(len(window_ends(n, window, stride)), window, 4, generator=gen)
    wins = axis_rotation("X", angles)
    ends = window_ends(n, window, stride)
    offline = cross_fade(wins, ends, n, stride, rotations=True)
    fader, parts = CrossFader(stride, rotations=True), []
    for k, e in enumerate(ends):
        first, frames = fader.push(wins[k][: min(window, e)], e, last=k == len(ends) - 1)
        assert first == sum(p.shape[0] for p in parts)
        parts.append(frames)
    torch.testing.assert_close(torch.cat(parts), offline)
    # And both are the rule itself: frames [e_k - S, e_k) blend window k (old) into window k + 1
    # (new) by sign-checked quaternion lerp; the rest come from one window unchanged.
    c, expect = blend_weights(stride), torch.empty_like(offline)
    expect[: ends[0] - stride] = wins[0][: ends[0] - stride]
    for k in range(1, len(ends)):
        lo, hi = ends[k - 1] - stride, ends[k - 1]
        old, new = wins[k - 1][window - stride :], wins[k][lo - (ends[k] - window) : hi - (ends[k] - window)]
        q = quat_lerp_sign_checked(matrix_to_quat(old), matrix_to_quat(new), c[:, None].expand(-1, 4))
        expect[lo:hi] = quat_to_matrix(q)
        expect[hi : ends[k] - (stride if k < len(ends) - 1 else 0)] = \
            wins[k][hi - (ends[k] - window) : window - (stride if k < len(ends) - 1 else 0)]
    torch.testing.assert_close(offline, expect, atol=1e-6, rtol=0)


def test_offline_blends_done_at_once_are_the_windows_blends_one_by_one():
    """Offline merging records its rotation blends and does them in one batch; the frames are
    bit for bit those of blending window by window (a last window off the grid included)."""
    n, window, stride = 157, 60, 30
    ends = window_ends(n, window, stride)
    gen = torch.Generator().manual_seed(3)
    wins = axis_rotation("Z", torch.rand(len(ends), window, 3, generator=gen) * 3.0)
    offline = cross_fade(wins, ends, n, stride, rotations=True)
    fader = CrossFader(stride, rotations=True)  # no deferral: each blend as it comes
    quats = matrix_to_quat(wins)
    one_by_one = torch.cat([fader.push(wins[k], e, last=k == len(ends) - 1, quats=quats[k])[1]
                            for k, e in enumerate(ends)])
    assert len(ends) == 5 and ends[-1] == n
    assert torch.equal(offline, one_by_one)


def test_the_windows_disagreement_is_their_distance_on_the_blended_frames():
    """Window k puts every joint at x = k cm: two windows blend a frame 1 cm apart = 10 mm,
    the frames one window gives alone have no disagreement (NaN); a stream's fader reports
    the same per output."""
    import numpy as np

    from diffcap.inference.sliding import causal_median, cross_fade_measured

    n, window, stride = 150, 60, 30
    shift = torch.tensor([0.01, 0.0, 0.0])
    wins, ends = _windows(n, window, stride, lambda k, w: torch.zeros(w, 4, 3) + k * shift)
    merged, d = cross_fade_measured(wins, ends, n, stride)
    torch.testing.assert_close(merged, cross_fade(wins, ends, n, stride), atol=0, rtol=0)  # one pass, both
    assert torch.isnan(d[:30]).all()
    torch.testing.assert_close(d[30:120], torch.full((90,), 10.0))
    assert torch.isnan(d[120:]).all()  # the last window's own frames
    fader = CrossFader(stride, measure=True)
    got = []
    for k, e in enumerate(ends):
        fader.push(wins[k], e, last=k == len(ends) - 1)
        got.append(fader.disagreement_mm)
    torch.testing.assert_close(torch.cat(got), d, equal_nan=True)
    with pytest.raises(ValueError, match="positions"):
        CrossFader(stride, rotations=True, measure=True)
    # The running median reads the frames before, NaN ignored, the same in pieces.
    x = np.array([1.0, np.nan, 3.0, 10.0, 2.0, 7.0, np.nan, np.nan, np.nan, 4.0])
    whole = causal_median(x, 3)
    np.testing.assert_array_equal(whole, [1.0, 1.0, 2.0, 6.5, 3.0, 7.0, 4.5, 7.0, np.nan, 4.0])
    parts = [causal_median(x[:4], 3), causal_median(x[4:7], 3, x[:4]), causal_median(x[7:], 3, x[:7])]
    np.testing.assert_array_equal(np.concatenate(parts), whole)
    assert causal_median(x[:0], 3, x).shape == (0,)
    with pytest.raises(ValueError, match="window"):
        causal_median(x, 0)
