import numpy as np
import pytest
import torch

from dlsr_torch.errors import ConfigError, DTypeError, NotFittedError, ShapeError
from dlsr_torch.patches import ChannelStandardizer, standardize


def _data(dtype=torch.float64, n=200, c=3, p=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    scale = torch.arange(1, c + 1, dtype=dtype).repeat_interleave(p * p)
    x = torch.randn(n, c * p * p, generator=g, dtype=dtype) * scale + 5 * scale
    mask = torch.rand(n, c * p * p, generator=g) > 0.3
    return x, mask


def test_stats_equal_numpy_masked():
    x, mask = _data()
    st = ChannelStandardizer(3, 2).fit(x, mask)
    xn = x.numpy().reshape(200, 3, 4).transpose(1, 0, 2).reshape(3, -1)
    mn = ~mask.numpy().reshape(200, 3, 4).transpose(1, 0, 2).reshape(3, -1)
    ma = np.ma.masked_array(xn, mn)
    np.testing.assert_allclose(st.mean_.numpy(), ma.mean(axis=1).data, rtol=1e-12)
    np.testing.assert_allclose(st.std_.numpy(), ma.std(axis=1).data, rtol=1e-10)
    assert st.mean_features().shape == (12,)
    assert torch.equal(st.mean_features()[:4], st.mean_[0].expand(4))


def test_streaming_equals_fit_and_lazy_finalize():
    x, mask = _data()
    full = ChannelStandardizer(3, 2).fit(x, mask)
    stream = ChannelStandardizer(3, 2)
    for i in range(0, 200, 37):
        stream.partial_fit(x[i : i + 37], mask[i : i + 37])
    out = stream.transform(x, mask)  # finalizes lazily
    torch.testing.assert_close(stream.mean_, full.mean_)
    torch.testing.assert_close(stream.std_, full.std_)
    torch.testing.assert_close(out, full(x, mask))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_transform_masked_zero_and_dtype(dtype):
    x, mask = _data(dtype)
    st = ChannelStandardizer(3, 2).fit(x, mask)
    out = st.transform(x, mask)
    assert out.dtype == dtype
    assert (out[~mask] == 0).all()
    valid = out.reshape(200, 3, 4)[mask.reshape(200, 3, 4)]
    assert torch.isfinite(out).all()
    ref = standardize(x, st.mean_features().to(dtype), st.std_features().to(dtype), mask)
    torch.testing.assert_close(out, ref)
    assert abs(float(valid.mean())) < 0.2
    # module == function, and (N, L, P) inputs work
    torch.testing.assert_close(st(x.view(20, 10, 12), mask.view(20, 10, 12)), out.view(20, 10, 12))


def test_constant_channel_and_state_dict():
    x, _ = _data()
    x[:, :4] = 3.0
    st = ChannelStandardizer(3, 2).fit(x)
    assert st.std_[0] == 1.0 and torch.isfinite(st.transform(x)).all()
    st2 = ChannelStandardizer(3, 2)
    st2.load_state_dict(st.state_dict())
    torch.testing.assert_close(st2.transform(x), st.transform(x))
    assert "n_channels=3" in repr(st)


def test_errors():
    st = ChannelStandardizer(3, 2)
    x, mask = _data()
    with pytest.raises(NotFittedError, match="not fitted"):
        st.transform(x)
    with pytest.raises(ShapeError, match="P=12"):
        st.fit(torch.randn(5, 11, dtype=torch.float64))
    with pytest.raises(ShapeError, match="mask"):
        st.fit(x, mask[:, :5])
    with pytest.raises(DTypeError, match="mask"):
        st.fit(x, mask.double())
    with pytest.raises(DTypeError, match="x"):
        st.fit(x.long())
    with pytest.raises(NotFittedError, match="no valid"):
        st.fit(x, torch.zeros_like(mask))
    with pytest.raises(ConfigError, match="n_channels"):
        ChannelStandardizer(0)
    with pytest.raises(ConfigError, match="patch_size"):
        ChannelStandardizer(8, -1)


@pytest.mark.parametrize("mode", ["center", "standardize"])
def test_normalize_patches_per_channel_over_the_valid_entries(mode):
    from dlsr_torch.patches import normalize_patches

    x, mask = _data(n=50)
    st = ChannelStandardizer(3, 2).fit(x, mask)
    z = st.transform(x, mask)
    mask[0] = False  # a patch with no valid entry
    mask[1, 4:8] = False  # a channel with no valid entry
    z = torch.where(mask, z, torch.zeros(()))
    got = normalize_patches(z, mask, 3, mode, 0.1)
    for i in range(50):  # brute force, entry by entry
        for c in range(3):
            sl = slice(4 * c, 4 * c + 4)
            m = mask[i, sl]
            want = torch.zeros(4, dtype=z.dtype)
            if m.any():
                d = z[i, sl][m] - z[i, sl][m].mean()
                want[m] = d / (d.square().mean() + 0.1).sqrt() if mode == "standardize" else d
            torch.testing.assert_close(got[i, sl], want, rtol=0, atol=1e-12)
    assert (got[~mask] == 0).all() and (got[0] == 0).all()
    # without a mask every entry counts; (N, L, P) batches work; "none" is the identity
    full = normalize_patches(z, None, 3, mode, 0.1).reshape(50, 3, 4)
    torch.testing.assert_close(full.sum(-1), torch.zeros(50, 3, dtype=z.dtype), rtol=0, atol=1e-12)
    torch.testing.assert_close(normalize_patches(z.view(5, 10, 12), mask.view(5, 10, 12), 3, mode, 0.1), got.view(5, 10, 12))
    assert normalize_patches(z, mask, 3, "none") is z
    # the standardizer's option: the same statistics, normalized output
    normed = ChannelStandardizer(3, 2, patch_norm=mode, patch_eps=0.1).fit(x, mask)
    plain = ChannelStandardizer(3, 2).fit(x, mask)
    torch.testing.assert_close(normed.mean_, plain.mean_)
    torch.testing.assert_close(normed.transform(x, mask), normalize_patches(plain.transform(x, mask), mask, 3, mode, 0.1))
    assert f"patch_norm={mode}" in repr(normed) and "patch_norm" not in repr(plain)
    with pytest.raises(ConfigError, match="patch_norm must be one of"):
        ChannelStandardizer(3, 2, patch_norm="local")
    with pytest.raises(ConfigError, match="patch_norm_eps"):
        normalize_patches(z, mask, 3, mode, 0.0)


def _crops(dtype, n=6, c=3, s=9, seed=1):
    g = torch.Generator().manual_seed(seed)
    crops = (torch.randn(n, c, s, s, generator=g) * 2 + 7).to(dtype)
    crops[:, 1] = 50 + 1e-3 * crops[:, 1]  # a channel with a large offset and a small spread
    mask = torch.rand(n, s, s, generator=g) > 0.25
    mask[0] = False  # a crop with no valid pixel
    mask[1, :5] = False  # patches with no valid pixel, next to partial ones
    mask[2] = True  # a fully valid crop
    return crops, mask


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("mode", ["none", "center", "standardize"])
def test_transform_crops_equals_extract_then_transform(mode, dtype):
    from dlsr_torch.patches import extract_patches, standardized_crop_patches

    crops, mask = _crops(dtype)
    x, m = extract_patches(crops, mask, 3)
    st = ChannelStandardizer(3, 3, patch_norm=mode, patch_eps=1e-3).fit(x, m)
    want = st.transform(x, m)
    got, counts, got_m = st.transform_crops(crops, mask, with_mask=True)
    assert got.dtype == dtype and got.shape == want.shape == (6, 49, 27)
    tol = dict(rtol=1e-4, atol=1e-4) if dtype == torch.float32 else dict(rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(got, want, **tol)
    assert torch.equal(got_m, m) and (got[~m] == 0).all()
    assert torch.equal(counts, m.reshape(6, 49, 3, 9)[:, :, 0].sum(-1).double())
    assert (counts[0] == 0).all() and (got[0] == 0).all() and (counts[2] == 9).all()
    # without the entry mask, and a stride of 2
    x2, m2 = extract_patches(crops, mask, 3, 2)
    got2, counts2, none = standardized_crop_patches(crops, mask, st.mean_.to(dtype), st.std_.to(dtype), 3, mode, 1e-3, stride=2)
    assert none is None and got2.shape == (6, 16, 27)
    torch.testing.assert_close(got2, st.transform(x2, m2), **tol)
    assert torch.equal(counts2 > 0, m2.any(dim=2))
    # only some patches, in any order: the same values as indexing the full returns
    pos = torch.tensor([48, 0, 7, 30, 31])
    got3, counts3, m3 = st.transform_crops(crops, mask, with_mask=True, positions=pos)
    assert got3.shape == (6, 5, 27)
    assert torch.equal(got3, got[:, pos]) and torch.equal(counts3, counts[:, pos]) and torch.equal(m3, got_m[:, pos])
    pos2 = torch.tensor([15, 1])
    got4 = standardized_crop_patches(crops, mask, st.mean_.to(dtype), st.std_.to(dtype), 3, mode, 1e-3, stride=2, positions=pos2)[0]
    assert torch.equal(got4, got2[:, pos2])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("mode", ["center", "standardize"])
def test_transform_crops_with_one_patch_per_crop(mode, dtype):
    """p = S: the only patch is a view of the crop, which is centred in place; the spread must
    come from the values before that (float64 crops share storage with their float64 copy)."""
    from dlsr_torch.patches import extract_patches

    crops, mask = _crops(dtype, s=4)
    x, m = extract_patches(crops, mask, 4)
    st = ChannelStandardizer(3, 4, patch_norm=mode, patch_eps=1e-3).fit(x, m)
    got = st.transform_crops(crops, mask)[0]
    tol = dict(rtol=1e-4, atol=1e-4) if dtype == torch.float32 else dict(rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(got, st.transform(x, m), **tol)


def test_transform_crops_errors():
    from dlsr_torch.patches import extract_patches

    crops, mask = _crops(torch.float64)
    x, m = extract_patches(crops, mask, 3)
    st = ChannelStandardizer(3, 3).fit(x, m)
    with pytest.raises(ShapeError, match="crops"):
        st.transform_crops(crops[:, :2], mask)
    with pytest.raises(ShapeError, match="crop_mask"):
        st.transform_crops(crops, mask[:, :5])
    with pytest.raises(DTypeError, match="crop_mask must be bool"):
        st.transform_crops(crops, mask.double())
    with pytest.raises(DTypeError):
        st.transform_crops(crops.long(), mask)
    with pytest.raises(NotFittedError):
        ChannelStandardizer(3, 3).transform_crops(crops, mask)


def test_nan_in_valid_entries_is_refused_and_under_the_mask_ignored():
    """A NaN or inf among the valid entries made a NaN mean and reset the std to 1 silently; it
    is refused, naming how many. Invalid entries may hold anything."""
    x, mask = _data()
    x[3, 5] = float("nan")
    x[7, 2] = float("inf")
    with pytest.raises(ValueError, match=r"x \(its valid entries\) has 2 NaN/inf entries"):
        ChannelStandardizer(3, 2).fit(x)
    mask[3, 5] = mask[7, 2] = False
    st = ChannelStandardizer(3, 2).fit(x, mask)
    assert torch.isfinite(st.mean_).all() and torch.isfinite(st.std_).all()


def test_streamed_statistics_survive_a_state_dict_round_trip():
    """After partial_fit and before any transform the statistics are not finalized yet; the
    state_dict finalizes them, so a loaded copy transforms as the original (it held mean 0 and
    std 1: a transform mean of 2.6 for data centred by the original)."""
    x, mask = _data()
    st = ChannelStandardizer(3, 2).partial_fit(x[:100], mask[:100]).partial_fit(x[100:], mask[100:])
    st2 = ChannelStandardizer(3, 2)
    st2.load_state_dict(st.state_dict())
    torch.testing.assert_close(st2.transform(x, mask), st.transform(x, mask))
    torch.testing.assert_close(st2.mean_, ChannelStandardizer(3, 2).fit(x, mask).mean_)
