"""EMA teacher: arithmetic by hand, the K schedule, buffers, resume."""
import numpy as np
import pytest
import torch
import torch.nn as nn

from cststereo.config import from_dict
from cststereo.errors import ConfigError, InputError
from cststereo.selftrain.ema import EMAConfig, EMATeacher, parse_every


def make_student(seed=0):
    torch.manual_seed(seed)
    return nn.Sequential(nn.Conv2d(1, 2, 1), nn.BatchNorm2d(2))


def set_params(model, value):
    with torch.no_grad():
        for i, p in enumerate(model.parameters()):
            p.fill_(value + i)


def test_initial_copy_is_frozen_eval_and_independent():
    student = make_student().train()
    teacher = EMATeacher(student, decay=0.9, every=10)
    assert not teacher.module.training and teacher.version == 0
    assert all(not p.requires_grad for p in teacher.module.parameters())
    for t, s in zip(teacher.module.parameters(), student.parameters()):
        assert torch.equal(t, s) and t.data_ptr() != s.data_ptr()
    set_params(student, 5.0)
    assert not torch.equal(next(teacher.module.parameters()), next(student.parameters()))
    out = teacher(torch.ones(1, 1, 2, 2))
    assert not out.requires_grad and not teacher.module.training


def test_two_updates_by_hand():
    lam = 0.9
    student = make_student()
    set_params(student, 1.0)
    teacher = EMATeacher(student, decay=lam, every=1)
    t0 = [p.detach().numpy().copy() for p in student.parameters()]
    set_params(student, 3.0)
    s1 = [p.detach().numpy().copy() for p in student.parameters()]
    teacher.update(student)
    set_params(student, -2.0)
    s2 = [p.detach().numpy().copy() for p in student.parameters()]
    teacher.update(student)
    for t, a0, a1, a2 in zip(teacher.module.parameters(), t0, s1, s2):
        t1 = lam * a0 + (1 - lam) * a1
        t2 = lam * t1 + (1 - lam) * a2
        np.testing.assert_allclose(t.numpy(), t2, rtol=1e-6, atol=1e-6)
    assert teacher.version == 2
    first = next(teacher.module.parameters()).flatten()[0].item()
    assert first == pytest.approx(0.81 * 1.0 + 0.09 * 3.0 + 0.1 * -2.0, abs=1e-6)


def test_buffers_are_copied_not_averaged():
    student = make_student()
    teacher = EMATeacher(student, decay=0.99, every=1)
    bn = student[1]
    with torch.no_grad():
        bn.running_mean.fill_(4.0)
        bn.running_var.fill_(9.0)
    bn.num_batches_tracked.fill_(7)
    teacher.update(student)
    tbn = teacher.module[1]
    assert torch.equal(tbn.running_mean, torch.full((2,), 4.0))
    assert torch.equal(tbn.running_var, torch.full((2,), 9.0))
    assert int(tbn.num_batches_tracked) == 7


def test_k_schedule_updates_at_multiples_of_k():
    student = make_student()
    teacher = EMATeacher(student, decay=0.5, every=3)
    updated = []
    for step in range(1, 11):
        set_params(student, float(step))
        if teacher.maybe_update(student, step):
            updated.append(step)
    assert updated == [3, 6, 9] and teacher.version == 3
    assert not teacher.maybe_update(student, 0)


@pytest.mark.parametrize("every", [None, "never"])
def test_never_keeps_the_teacher_frozen(every):
    student = make_student()
    teacher = EMATeacher(student, decay=0.5, every=every)
    before = [p.clone() for p in teacher.module.parameters()]
    for step in range(1, 201):
        set_params(student, float(step))
        assert not teacher.maybe_update(student, step)
    assert teacher.version == 0
    assert all(torch.equal(a, b) for a, b in zip(before, teacher.module.parameters()))


def test_state_dict_resume_is_exact():
    student = make_student()
    teacher = EMATeacher(student, decay=0.7, every=2)
    for step in range(1, 5):
        set_params(student, step * 0.5)
        teacher.maybe_update(student, step)
    state = teacher.state_dict()
    resumed = EMATeacher(make_student(seed=1), decay=0.7, every=2)
    resumed.load_state_dict(state)
    assert resumed.version == teacher.version == 2
    for step in range(5, 9):
        set_params(student, step * 0.5)
        teacher.maybe_update(student, step)
        resumed.maybe_update(student, step)
    for a, b in zip(teacher.module.state_dict().values(), resumed.module.state_dict().values()):
        assert torch.equal(a, b)
    assert not resumed.module.training and all(not p.requires_grad for p in resumed.module.parameters())


def test_wrapped_student_and_mismatch():
    student = make_student()
    teacher = EMATeacher(nn.DataParallel(student), decay=0.5, every=1)
    assert set(teacher.module.state_dict()) == set(student.state_dict())
    before = [p.detach().clone() for p in teacher.module.parameters()]
    set_params(student, 2.0)
    teacher.update(nn.DataParallel(student))
    assert teacher.version == 1
    for i, (b, p) in enumerate(zip(before, teacher.module.parameters())):  # averaged with the unwrapped student
        assert torch.allclose(p, 0.5 * b + 0.5 * (2.0 + i))
    with pytest.raises(InputError, match="differ"):
        teacher.update(nn.Sequential(nn.Conv2d(1, 3, 1)))


def test_parse_every_and_config():
    assert parse_every("never") is None and parse_every(None) is None
    assert parse_every("10") == 10 and parse_every(1) == 1
    for bad in (0, -1, 1.5, "often", True):
        with pytest.raises(ConfigError):
            parse_every(bad)
    assert EMAConfig() == EMAConfig(decay=0.99, every=100)
    cfg = from_dict(EMAConfig, {"every": "never", "decay": "0.9"})
    teacher = EMATeacher.from_config(make_student(), cfg)
    assert teacher.every is None and teacher.decay == 0.9
    assert from_dict(EMAConfig, {"every": "10"}).every == 10
    with pytest.raises(ConfigError):
        from_dict(EMAConfig, {"every": "sometimes"})
    with pytest.raises(ConfigError):
        EMAConfig(decay=1.5)
