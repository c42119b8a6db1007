"""Losses against hand values; gradients reach only the student's predictions."""
import pytest
import torch

from cststereo.errors import InputError
from cststereo.losses import iteration_weights, selftrain_loss, sequence_loss


def t(values):
    return torch.tensor(values, dtype=torch.float32).view(1, 1, 2, 2)


def test_iteration_weights():
    assert iteration_weights(1) == [1.0]
    assert iteration_weights(2) == pytest.approx([0.9 ** 15, 1.0])
    assert iteration_weights(16) == pytest.approx([0.9 ** (15 - i) for i in range(16)])  # gamma_adj = 0.9
    w22 = iteration_weights(22)
    assert w22[0] == pytest.approx(0.9 ** 15) and w22[-1] == 1.0
    assert w22[-2] == pytest.approx(0.9 ** (15 / 21))
    assert iteration_weights(3, gamma=0.8, adjust_gamma=False) == pytest.approx([0.64, 0.8, 1.0])
    with pytest.raises(InputError):
        iteration_weights(0)


def test_sequence_loss_hand_values():
    gt = t([[1.0, 2.0], [3.0, 800.0]])  # 800 >= max_disp: ignored
    valid = torch.tensor([[True, True], [False, True]]).view(1, 1, 2, 2)  # pixel (1, 0) invalid
    p1 = t([[2.0, 2.0], [9.0, 0.0]])  # errors on counted pixels: 1, 0
    p2 = t([[1.5, 4.0], [0.0, 0.0]])  # errors: 0.5, 2
    loss, m = sequence_loss([p1, p2], gt, valid, gamma=0.9, max_disp=700)
    expect = 0.9 ** 15 * (1 + 0) / 2 + 1.0 * (0.5 + 2) / 2
    assert float(loss.detach()) == pytest.approx(expect, rel=1e-6)
    assert m["epe"] == pytest.approx(1.25) and m["bad1"] == pytest.approx(0.5)
    assert m["bad3"] == 0.0 and m["loss"] == pytest.approx(expect, rel=1e-6)


def test_sequence_loss_without_valid_pixels_is_zero_with_graph():
    pred = t([[1.0, 2.0], [3.0, 4.0]]).requires_grad_()
    loss, m = sequence_loss([pred], t([[0.0] * 2] * 2), torch.zeros(1, 1, 2, 2, dtype=torch.bool))
    assert float(loss.detach()) == 0.0 and m["epe"] == 0.0
    loss.backward()
    assert torch.equal(pred.grad, torch.zeros_like(pred))


def test_selftrain_loss_hand_values_pixels_and_weights():
    pseudo = t([[1.0, 2.0], [3.0, 4.0]])
    weight = t([[1.0, 0.5], [0.0, 0.25]])
    inside = torch.tensor([[True, True], [True, False]]).view(1, 1, 2, 2)
    p1 = t([[2.0, 2.0], [3.0, 4.0]])  # |e| = 1, 0, 0, 0
    p2 = t([[1.0, 6.0], [5.0, 0.0]])  # |e| = 0, 4, 2, 4 (last outside)
    loss, m = selftrain_loss([p1, p2], pseudo, weight, inside, gamma=0.9)
    num1, num2 = 1.0 * 1, 0.5 * 4 + 0.0 * 2
    expect = 0.9 ** 15 * num1 / 3 + num2 / 3
    assert float(loss.detach()) == pytest.approx(expect, rel=1e-6)
    assert m["mean_weight"] == pytest.approx(1.5 / 3)
    assert m["frac_weight_gt_0.5"] == pytest.approx(1 / 3)
    assert m["l1"] == pytest.approx(6.0 / 3)
    loss_w, _ = selftrain_loss([p1, p2], pseudo, weight, inside, normalize="weights")
    assert float(loss_w.detach()) == pytest.approx(0.9 ** 15 * num1 / 1.5 + num2 / 1.5, rel=1e-6)
    loss_all, _ = selftrain_loss([p2], pseudo, torch.ones_like(weight))
    assert float(loss_all.detach()) == pytest.approx((0 + 4 + 2 + 4) / 4)


def test_selftrain_loss_init_disparity_term_hand_values():
    """IGEV's initial disparity: smooth L1 (beta 1) weighted by w * m, same denominator."""
    pseudo = t([[1.0, 2.0], [3.0, 4.0]])
    weight = t([[1.0, 0.5], [0.25, 1.0]])
    inside = torch.tensor([[True, True], [True, False]]).view(1, 1, 2, 2)
    pred = pseudo.clone()  # the iterations are exact: only the init term counts
    init = t([[1.5, 5.0], [3.0, 0.0]]).requires_grad_()  # |e| = 0.5 (quadratic), 3 (linear), 0, outside
    loss, m = selftrain_loss([pred], pseudo, weight, inside, init_up=init, init_weight=2.0)
    term = (1.0 * 0.5 * 0.5 ** 2 + 0.5 * (3 - 0.5)) / 3
    assert m["init_loss"] == pytest.approx(term, rel=1e-6)
    assert float(loss.detach()) == pytest.approx(2.0 * term, rel=1e-6)
    loss.backward()
    expect = 2.0 * t([[1.0 * 0.5, 0.5 * 1.0], [0.0, 0.0]]) / 3
    torch.testing.assert_close(init.grad, expect)
    plain, m0 = selftrain_loss([pred], pseudo, weight, inside, init_up=init, init_weight=0.0)
    assert float(plain) == 0.0 and "init_loss" not in m0


def test_selftrain_gradient_only_into_the_student():
    pseudo = t([[1.0, 2.0], [3.0, 4.0]]).requires_grad_()
    weight = t([[1.0, 0.5], [0.2, 0.0]]).requires_grad_()
    pred = t([[2.0, 1.0], [3.5, 0.0]]).requires_grad_()
    loss, _ = selftrain_loss([pred], pseudo, weight)
    loss.backward()
    assert pseudo.grad is None and weight.grad is None
    expect = weight.detach() * torch.sign(pred.detach() - pseudo.detach()) / 4
    torch.testing.assert_close(pred.grad, expect)


def test_loss_shape_errors():
    a = torch.zeros(1, 1, 2, 2)
    with pytest.raises(InputError):
        selftrain_loss([torch.zeros(1, 1, 2, 3)], a, a)
    with pytest.raises(InputError):
        selftrain_loss([a], a, torch.zeros(1, 1, 3, 2))
    with pytest.raises(InputError):
        selftrain_loss([a], a, a, normalize="sum")
    with pytest.raises(InputError):
        sequence_loss([], a, a.bool())
