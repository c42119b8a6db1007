"""cststereo.resize: the one definition of working sizes and of resizing disparity between sizes."""
import torch
import torch.nn.functional as F

from cststereo.resize import resize_disparity, resize_image, scaled_size


def test_scaled_size_rounds_and_keeps_one_pixel():
    assert scaled_size(375, 450, 0.5) == (188, 225)  # 187.5 rounds to even, 225 exact
    assert scaled_size(100, 200, 1.5) == (150, 300)
    assert scaled_size(3, 5, 0.01) == (1, 1)


def test_a_plane_resized_keeps_its_geometry():
    # d(x) = a + b * x_centre on a 24x40 grid; at width W the same surface reads
    # d'(x') = (W / 40) * d(x' * 40 / W + (40 / W - 1) / 2) with pixel centres aligned (half-pixel
    # convention of align_corners=False); in the interior bilinear resampling of a plane is exact
    h, w, a, b = 24, 40, 3.0, 0.25
    x = torch.arange(w, dtype=torch.float32)
    disp = (a + b * x).expand(1, 1, h, w).contiguous()
    for new_w in (20, 60, 80):
        out = resize_disparity(disp, h, new_w)
        assert out.shape == (1, 1, h, new_w)
        ratio = new_w / w
        xs = (torch.arange(new_w, dtype=torch.float32) + 0.5) / ratio - 0.5  # source column of each centre
        expect = ratio * (a + b * xs)
        inner = slice(2, new_w - 2)
        assert torch.allclose(out[0, 0, :, inner], expect[inner].expand(h, -1), atol=1e-4), new_w


def test_constant_disparity_scales_by_the_width_ratio_actually_applied():
    disp = torch.full((2, 1, 15, 31), 6.0)
    out = resize_disparity(disp, 30, 61)  # 61 / 31, not 2
    assert torch.allclose(out, torch.full_like(out, 6.0 * 61 / 31))
    assert resize_disparity(disp, 15, 31) is disp  # same size: untouched


def test_resize_image_antialiases_only_when_shrinking():
    img = torch.rand(1, 3, 32, 48) * 255
    small = resize_image(img, (16, 24))
    assert torch.allclose(small, F.interpolate(img, size=(16, 24), mode="bilinear", align_corners=False,
                                               antialias=True))
    assert not torch.allclose(small, F.interpolate(img, size=(16, 24), mode="bilinear", align_corners=False))
    big = resize_image(img, (64, 96))
    assert torch.allclose(big, F.interpolate(img, size=(64, 96), mode="bilinear", align_corners=False))


def test_resize_view_is_the_antialiased_resize_clamped_to_the_image_range():
    from cststereo.resize import resize_view

    board = ((torch.arange(40)[:, None] // 2 + torch.arange(60)[None] // 2) % 2).float().expand(1, 3, 40, 60) * 255
    small = resize_view(board, (15, 22))
    plain = F.interpolate(board, size=(15, 22), mode="bilinear", align_corners=False, antialias=True)
    assert small.dtype == torch.float32 and small.min() >= 0 and small.max() <= 255
    assert torch.equal(small, plain.clamp(0, 255))
    assert torch.equal(resize_view(board.to(torch.uint8), (15, 22)), small)  # any dtype in, float32 out
