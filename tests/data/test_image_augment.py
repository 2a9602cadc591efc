"""Stage I's training image augmentation: geometry carried in post_rot / post_tran, torchvision's colours."""
import cv2
import numpy as np
import pytest
import torch
from torchvision.transforms.v2 import functional as TF

from bev2pr.data import BEVPretrainDataModule, ImageAugment, ResizeCrop
from bev2pr.geometry import apply_post, undo_post

GEOMETRY = ImageAugment(scale=(0.8, 1.2), rotate_deg=10.0, shift=0.1, flip=0.5)


def _centroid(image: np.ndarray) -> np.ndarray:
    g = image[..., 0].astype(float)
    ys, xs = np.mgrid[0:g.shape[0], 0:g.shape[1]]
    return np.array([(xs * g).sum() / g.sum(), (ys * g).sum() / g.sum()])


def test_a_point_of_the_camera_frame_lands_where_the_augmented_post_says():
    """Project a 3-D point (intrinsics, then resize + crop), draw a dot there, augment: the dot's centroid is
    where ``apply_post`` of the augmented matrices puts the point, and ``undo_post`` + the intrinsics give the
    3-D point back (what lifting does), for mirrored draws too."""
    K = np.array([[500.0, 0, 240.0], [0, 500.0, 135.0], [0, 0, 1]])
    post_rot, post_tran = ResizeCrop((176, 64)).matrices(480, 270)
    rng = np.random.default_rng(0)
    flips = checked = 0
    while checked < 12:
        X = np.array([rng.uniform(-3, 3), rng.uniform(0.2, 1.4), rng.uniform(6, 30)])
        uvd = np.append((K @ X / X[2])[:2], X[2])
        key = int(rng.integers(1 << 30))
        m = GEOMETRY.draw(176, 64, np.random.default_rng(key))[0]
        u, v, _ = apply_post(post_rot, post_tran, uvd)
        target = m[:, :2] @ (u, v) + m[:, 2]
        if not (8 <= u < 168 and 8 <= v < 56 and 8 <= target[0] < 168 and 8 <= target[1] < 56):
            continue
        checked += 1
        flips += m[0, 0] * m[1, 1] - m[0, 1] * m[1, 0] < 0
        img = np.zeros((64, 176, 3), np.uint8)
        cv2.circle(img, (int(round(u * 16)), int(round(v * 16))), 16 * 3, (255, 255, 255), -1, cv2.LINE_AA, shift=4)
        out, rot2, tran2 = GEOMETRY(img, post_rot, post_tran, np.random.default_rng(key))
        pred = apply_post(rot2, tran2, uvd)
        assert np.abs(_centroid(out) - pred[:2]).max() < 0.35, (checked, _centroid(out), pred)
        back = undo_post(rot2, tran2, pred)
        assert np.allclose(np.linalg.solve(K, np.array([back[0], back[1], 1.0])) * back[2], X, atol=1e-6)
    assert 0 < flips < checked  # both mirrored and plain draws were checked


def test_colours_follow_torchvision():
    """Brightness → contrast → saturation equal torchvision's functional ops on uint8 (±1 level: rounding)."""
    rng = np.random.default_rng(1)
    img = rng.integers(0, 256, (24, 40, 3), dtype=np.uint8)
    aug = ImageAugment(brightness=0.6, contrast=0.4, saturation=0.5)
    for seed in range(4):
        out, rot, tran = aug(img, np.eye(3), np.zeros(3), np.random.default_rng(seed))
        m, (b, c, s) = aug.draw(40, 24, np.random.default_rng(seed))
        assert np.array_equal(m, [[1, 0, 0], [0, 1, 0]])
        ref = torch.from_numpy(img).permute(2, 0, 1).float() / 255
        ref = TF.adjust_saturation(TF.adjust_contrast(TF.adjust_brightness(ref, b), c), s)
        ref = (ref * 255).permute(1, 2, 0).numpy()
        assert np.abs(out.astype(float) - ref).max() <= 1.0 + 1e-4, seed
        assert np.array_equal(rot, np.eye(3)) and np.array_equal(tran, np.zeros(3))  # colours move no pixel


def test_the_defaults_change_nothing():
    img = np.random.default_rng(2).integers(0, 256, (16, 32, 3), dtype=np.uint8)
    rot, tran = np.diag([0.5, 0.5, 1.0]), np.array([1.0, -2.0, 0.0])
    out, rot2, tran2 = ImageAugment()(img, rot, tran, np.random.default_rng(0))
    assert np.array_equal(out, img) and np.allclose(rot2, rot) and np.allclose(tran2, tran)


@pytest.mark.parametrize("kwargs,match", [
    ({"scale": (1.1, 0.9)}, r"scale must be \(low, high\) with 0 < low ≤ high"),
    ({"scale": 1.1}, "scale must be"),
    ({"rotate_deg": -1}, r"rotate_deg must be a number in \[0, 180\]"),
    ({"flip": 2}, r"flip must be a number in \[0, 1\]"),
    ({"brightness": "lots"}, r"brightness must be a number in \[0, 1\]"),
])
def test_bad_options_are_named(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ImageAugment(**kwargs)


def test_stage1_augments_training_images_only_and_reproducibly(tiny_root):
    """Training items: augmented, the same for the same (seed, epoch, item), new in a new epoch, ground truth
    untouched. Test items: never augmented."""
    kw = dict(transform=ResizeCrop((176, 64)), num_workers=0, pin_memory=False)
    plain = BEVPretrainDataModule(str(tiny_root), **kw)
    plain.setup("fit")
    dm = BEVPretrainDataModule(str(tiny_root), augment={"scale": [0.9, 1.1], "flip": 0.5, "brightness": 0.5},
                               seed=3, **kw)
    dm.setup("fit")
    a, again, later = dm.train_set[(5, 0)], dm.train_set[(5, 0)], dm.train_set[(5, 1)]
    ref = plain.train_set[5]
    assert torch.equal(a["image"], again["image"]) and torch.equal(a["post_rot"], again["post_rot"])
    assert not torch.equal(a["image"], later["image"]) and not torch.equal(a["image"], ref["image"])
    assert torch.equal(a["gt"], ref["gt"]) and torch.equal(a["intrinsics"], ref["intrinsics"])
    for k in (0, len(dm.val_set) - 1):
        assert all(torch.equal(dm.val_set[k][f], plain.val_set[k][f]) for f in ("image", "post_rot", "post_tran"))
    keys = [key for key in dm.train_dataloader().sampler]
    assert sorted(k for k, _ in keys) == list(range(len(dm.train_set)))  # every sample once per epoch
    with pytest.raises(TypeError, match="augment must be a ImageAugment or a mapping of its fields"):
        BEVPretrainDataModule(str(tiny_root), augment={"zoom": 2}, **kw)
