"""Output smoothing: known cases on rotations, and the stream's smoother giving exactly the
offline result whatever the chunking."""

import pytest
import torch

from diffcap.geometry import axis_angle_to_matrix, matrix_to_axis_angle
from diffcap.inference.smoothing import StreamSmoother, smooth_rotations


def test_a_constant_or_uniform_turn_is_kept():
    still = axis_angle_to_matrix(torch.tensor([0.3, -0.2, 0.5])).expand(40, 24, 3, 3)
    assert torch.allclose(smooth_rotations(still, 2), still, atol=1e-6)
    # A uniform turn about one axis: the centred mean of equally spaced angles is the centre.
    angle = torch.linspace(0.0, 2.0, 40)
    turn = axis_angle_to_matrix(torch.stack([torch.zeros(40), angle, torch.zeros(40)], -1))
    turn = turn[:, None].expand(40, 24, 3, 3)
    got = matrix_to_axis_angle(smooth_rotations(turn, 2))[:, 0, 1]
    assert torch.allclose(got[2:-2], angle[2:-2], atol=1e-4)  # radians; the ends repeat the edge frame


def test_frame_rate_noise_is_taken_out_and_signs_do_not_matter():
    torch.manual_seed(0)
    n = 200
    base = torch.stack([torch.zeros(n), torch.linspace(0, 1, n), torch.zeros(n)], -1)
    noisy = base + 0.05 * torch.randn(n, 3)  # 0.05 rad of white noise per frame
    R = axis_angle_to_matrix(noisy)[:, None].expand(n, 24, 3, 3)
    err = lambda x: (matrix_to_axis_angle(x[:, 0]) - base).norm(dim=-1)[5:-5].mean()  # noqa: E731
    assert err(smooth_rotations(R, 2)) < 0.6 * err(R)


@pytest.mark.parametrize("chunks", [[7, 3, 50, 1, 39], [100], [1] * 100, [2, 98]])
def test_the_stream_smoother_equals_offline(chunks):
    torch.manual_seed(1)
    R = axis_angle_to_matrix(torch.randn(100, 24, 3) * 0.4)
    trans = torch.randn(100, 3)
    sm = StreamSmoother(2)
    outs, riders, at = [], [], 0
    for c in chunks:
        got = sm.push(R[at : at + c], trans[at : at + c])
        at += c
        if got is not None:
            outs.append(got[0])
            riders.append(got[1])
            assert sum(o.shape[0] for o in outs) <= at - 2  # held back two frames
    got = sm.flush()
    outs.append(got[0])
    riders.append(got[1])
    assert torch.allclose(torch.cat(outs), smooth_rotations(R, 2), atol=1e-6)
    assert torch.equal(torch.cat(riders), trans)  # riders pass through, in order
    assert sm.flush() is None


def test_off_is_the_identity():
    R = axis_angle_to_matrix(torch.randn(10, 24, 3))
    assert torch.equal(smooth_rotations(R, 0), R)
    assert torch.equal(StreamSmoother(0).push(R)[0], R)
