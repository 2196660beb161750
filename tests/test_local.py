"""Local statistics over patches: the fused kernel's per-patch sums against an independent numpy
implementation (its own membership and its own parallel transport, by Rodrigues rotation), the
partition identity, and the frame independence of the transported α under exact alm rotations."""

from functools import partial

import healpy as hp
import numpy as np
import pytest

from ensemble import beams, generators, masks, patches, sphere, statistics

LOCAL = ("tensor_local", "alpha_transported", "D_local", "V0_local", "V1_local", "V2_local")


def rodrigues_beta(p: np.ndarray, c: np.ndarray) -> np.ndarray:
    """β per pixel ``p (n, 3)`` for centre ``c (3,)``: e_θ(c) rotated about c × p by the angle
    between them, then its angle from e_θ(p) towards e_φ(p)."""
    theta_c, phi_c = hp.vec2ang(c)
    e_theta_c = np.array([np.cos(theta_c[0]) * np.cos(phi_c[0]), np.cos(theta_c[0]) * np.sin(phi_c[0]),
                          -np.sin(theta_c[0])])
    axis = np.cross(c, p)
    sin_d = np.linalg.norm(axis, axis=1)
    axis = axis / np.where(sin_d > 0, sin_d, 1.0)[:, None]
    cos_d = p @ c
    v = e_theta_c[None]
    moved = (v * cos_d[:, None] + np.cross(axis, v) * sin_d[:, None]
             + axis * (axis @ e_theta_c)[:, None] * (1 - cos_d)[:, None])
    theta, phi = hp.vec2ang(p)
    e_theta = np.stack([np.cos(theta) * np.cos(phi), np.cos(theta) * np.sin(phi), -np.sin(theta)], -1)
    e_phi = np.stack([-np.sin(phi), np.cos(phi), np.zeros_like(phi)], -1)
    return np.where(sin_d > 0, np.arctan2(np.sum(moved * e_phi, 1), np.sum(moved * e_theta, 1)), 0.0)


def reference(maps, footprint, scheme, nu, dnu):
    """Per patch (in the order of the kept patch ids): tensor [a, b, c], α transported, D,
    V0, V1, V2, one masked pass per patch and threshold (METHOD.md §3, §5, §10)."""
    u, gt, gp, h11, h22, h12 = (np.asarray(m, np.float64) for m in maps)
    mask = footprint.mask
    mean, std = u[mask].mean(), u[mask].std()
    x, gt, gp, h11, h22, h12 = (u - mean) / std, gt / std, gp / std, h11 / std, h22 / std, h12 / std
    nside = hp.npix2nside(u.size)
    vec = np.array(hp.pix2vec(nside, np.arange(u.size))).T
    theta, phi = hp.pix2ang(nside, np.arange(u.size))
    e_theta = np.stack([np.cos(theta) * np.cos(phi), np.cos(theta) * np.sin(phi), -np.sin(theta)], -1)
    e_phi = np.stack([-np.sin(phi), np.cos(phi), np.zeros_like(phi)], -1)
    g3 = gt[:, None] * e_theta + gp[:, None] * e_phi
    w = np.zeros(u.size)
    w[footprint.pixels] = footprint.weights
    grad = np.hypot(gt, gp)
    domega = 4 * np.pi / u.size
    if scheme.radius_deg is None:
        coarse = hp.vec2pix(scheme.nside, *vec.T)
        centres = np.array(hp.pix2vec(scheme.nside, np.arange(12 * scheme.nside**2))).T
        members = [(coarse == i) for i in range(centres.shape[0])]
    else:
        centres = scheme.centre_vectors()
        members = [vec @ c >= np.cos(np.radians(scheme.radius_deg)) - 1e-15 for c in centres]
    out = {k: [] for k in LOCAL}
    for c, inside in zip(centres, members):
        fraction = (inside & mask).sum() / inside.sum()
        if not (inside & mask).any() or fraction < scheme.min_fraction:
            continue
        sel = inside & mask
        beta = rodrigues_beta(vec[sel], c)
        area = sel.sum() * domega
        tensor, alpha_t, v0, v1, v2 = [], [], [], [], []
        for level in nu:
            b = (x[sel] - level >= -dnu / 2) & (x[sel] - level < dnu / 2) & (grad[sel] > 0)
            wc = domega / (16 * np.pi * dnu) / grad[sel][b]
            ta, tb, tc = wc * gp[sel][b] ** 2, wc * gt[sel][b] ** 2, wc * gt[sel][b] * gp[sel][b]
            tensor.append([ta.sum(), tb.sum(), tc.sum()])
            z = np.sum(((ta - tb) - 2j * tc) * np.exp(-2j * beta[b]))
            tr = ta.sum() + tb.sum()
            with np.errstate(invalid="ignore"):
                alpha_t.append((tr - abs(z)) / (tr + abs(z)))
            v0.append(np.sum(x[sel] >= level) * domega / area)
            v1.append(np.sum(domega * grad[sel][b] / dnu) / (4 * area))
            kappa = (2 * gt * gp * h12 - gt**2 * h22 - gp**2 * h11)[sel][b] / grad[sel][b] ** 2
            v2.append(np.sum(domega * kappa / dnu) / (2 * np.pi * area))
        m = (w[sel, None, None] * g3[sel, :, None] * g3[sel, None, :]).sum(0)
        frame = np.stack(_frame(c), -1)
        evals = np.linalg.eigvalsh(frame.T @ m @ frame)
        for k, v in zip(LOCAL, (tensor, alpha_t, evals[1] / evals[0], v0, v1, v2)):
            out[k].append(v)
    return {k: np.array(v) for k, v in out.items()}


def _frame(c):
    theta, phi = hp.vec2ang(c)
    t, f = theta[0], phi[0]
    return [np.array([np.cos(t) * np.cos(f), np.cos(t) * np.sin(f), -np.sin(t)]), np.array([-np.sin(f), np.cos(f), 0.0])]


def smooth_maps(nside, seed, fwhm_arcmin):
    lmax = 3 * nside - 1
    gen = generators.GaussianSI(generators.toy_spectrum(lmax, ell0=lmax / 4), nside, root_seed=seed, lmax=lmax,
                                bl=beams.gaussian_beam(fwhm_arcmin, lmax), second_derivatives=True)
    return gen.draw_batch([0])[0]


SCHEMES = [patches.Patches(nside=2, min_fraction=0.0), patches.Patches(nside=2, min_fraction=0.6),
           patches.Patches(nside=1, radius_deg=35.0, min_fraction=0.3),
           patches.Patches(radius_deg=50.0, centres=((10.0, 80.0), (200.0, -30.0), (0.0, 0.0), (123.0, 89.9)))]


@pytest.mark.parametrize("scheme", SCHEMES, ids=["partition", "partition-kept", "discs", "centres"])
@pytest.mark.parametrize("cut", [0.0, 20.0])
def test_local_sums_equal_a_per_patch_numpy_reference(scheme, cut):
    nside = 32
    maps = smooth_maps(nside, 3, 240.0)
    footprint = masks.Footprint(masks.galactic_cut(nside, cut))
    thresholds = statistics.Thresholds.uniform(-1.5, 1.5, 7)
    ds = statistics.measure(maps, footprint, thresholds, patches=scheme, statistics=LOCAL, directions_nside=None)
    ref = reference(maps, footprint, scheme, thresholds.values, thresholds.dnu)
    assert ds.sizes["patch"] == len(ref["D_local"])
    for name in LOCAL:
        np.testing.assert_allclose(ds[name].values, ref[name], rtol=1e-10, atol=1e-12, err_msg=name)


def test_untransported_patch_sums_over_a_partition_give_the_global_sums():
    nside = 64
    maps = smooth_maps(nside, 4, 120.0)
    footprint = masks.Footprint(masks.galactic_cut(nside, 12.7))
    names = ("tensor", "M", "V0", "V1", "V2", "tensor_local", "V0_local", "V1_local", "V2_local")
    scheme = patches.Patches(nside=4, min_fraction=0.0)
    ds = statistics.measure(maps, footprint, statistics.Thresholds.uniform(), patches=scheme, statistics=names)
    share = (ds.patch_pixels / ds.patch_pixels.sum()).values[:, None]
    np.testing.assert_allclose(ds.tensor_local.sum("patch"), ds.tensor, rtol=1e-12)
    for k in ("V0", "V1", "V2"):
        np.testing.assert_allclose((ds[f"{k}_local"] * share).sum("patch"), ds[k], rtol=1e-12, atol=1e-14)
    layout = scheme.layout(footprint)
    assert len(layout.groups) == 1 and layout.pixels.sum() == footprint.pixels.size


@pytest.mark.parametrize("scheme", [patches.Patches(nside=2, min_fraction=0.0), patches.Patches(nside=2),
                                    patches.Patches(nside=2, radius_deg=30.0)], ids=["partition", "kept", "discs"])
def test_asking_for_patches_leaves_the_global_statistics(scheme):
    """With patches the global sums are the sums over the first group of disjoint patches (and
    the pixels of none): equal to rounding; the counts exactly."""
    maps = smooth_maps(32, 5, 240.0)
    footprint = masks.Footprint(masks.galactic_cut(32, 10.0))
    thresholds = statistics.Thresholds.uniform(-1.5, 1.5, 7)
    names = ("alpha", "tensor", "D", "M", "V0", "V1", "V2", "bin_pixels")
    plain = statistics.measure(maps, footprint, thresholds, statistics=names)
    local = statistics.measure(maps, footprint, thresholds, statistics=names + ("alpha_local", "V0_local", "V2_local"),
                               patches=scheme)
    assert (len(scheme.layout(footprint).groups) == 1) == (scheme.radius_deg is None)
    for name in names:
        if name in ("V0", "bin_pixels"):
            np.testing.assert_array_equal(plain[name].values, local[name].values, err_msg=name)
        else:
            np.testing.assert_allclose(plain[name].values, local[name].values, rtol=1e-12, atol=1e-14, err_msg=name)


def rotation_matrix(psi, theta, phi):
    """The rotation of :func:`ensemble.sphere.rotate_alm` (ZYZ, active: z goes to R z)."""
    def rz(a):
        return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])

    def ry(a):
        return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])

    return rz(phi) @ ry(theta) @ rz(psi)


def lonlat(vectors):
    return (np.degrees(np.arctan2(vectors[:, 1], vectors[:, 0])) % 360,
            np.degrees(np.arcsin(np.clip(vectors[:, 2], -1, 1))))


def disc_alphas(alm, nside, centres, thresholds):
    lon, lat = lonlat(centres)
    scheme = patches.Patches(radius_deg=45.0, centres=tuple(zip(lon, lat)), min_fraction=0.0)
    ds = statistics.measure(sphere.synthesis_with_derivatives(alm, nside), masks.Footprint.full_sky(nside), thresholds,
                            patches=scheme, statistics=("alpha_local", "alpha_transported"), directions_nside=None)
    return ds.alpha_local.values, ds.alpha_transported.values


@pytest.mark.slow
def test_transported_alpha_follows_a_rotation_of_the_sky_and_the_untransported_does_not():
    """Discs centred at n in the rotated map against discs at R⁻¹n in the original: the
    transported α agrees within the pixelisation noise, measured under rotations about the
    polar axis (which leave the (e_θ, e_φ) frames unchanged, so any change there is
    pixelisation); the untransported α changes by several times that when the rotation carries
    equatorial discs to high latitude."""
    nside, lmax = 256, 383
    gen = generators.GaussianSI(generators.toy_spectrum(lmax), nside, root_seed=7, lmax=lmax,
                                bl=beams.gaussian_beam(60.0, lmax))
    thresholds = statistics.Thresholds.uniform(-1.5, 1.5, 7)
    lat, lon = np.radians(75.0), np.radians([0.0, 90.0, 180.0, 270.0])
    centres = np.stack([np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.full(4, np.sin(lat))], -1)
    differences = {"polar axis": [], "general": []}
    for sim in range(4):
        alm = gen.alm(sim)
        for kind, angles in (("polar axis", (0.0, 0.0, 0.37 + sim)), ("general", (0.3 + sim, -np.pi / 2, 0.2))):
            back = (rotation_matrix(*angles).T @ centres.T).T
            rotated = disc_alphas(sphere.rotate_alm(alm, *angles), nside, centres, thresholds)
            original = disc_alphas(alm, nside, back, thresholds)
            differences[kind].append([r - o for r, o in zip(rotated, original)])
    rms = {k: np.sqrt(np.mean(np.square(v), axis=(0, 2, 3))) for k, v in differences.items()}  # [local, transported]
    noise = rms["polar axis"][1]
    print(f"rms differences: pixelisation {noise:.2e}; general rotation transported {rms['general'][1]:.2e}, "
          f"untransported {rms['general'][0]:.2e}")
    assert rms["general"][1] < 1.6 * noise
    assert rms["general"][0] > 3.0 * noise


def test_exact_pixel_symmetries_leave_both_alphas_unchanged():
    nside, lmax = 64, 191
    gen = generators.GaussianSI(generators.toy_spectrum(lmax), nside, root_seed=8, lmax=lmax,
                                bl=beams.gaussian_beam(120.0, lmax))
    thresholds = statistics.Thresholds.uniform(-1.5, 1.5, 7)
    centres = np.array([[0.6, 0.0, 0.8], [0.0, -0.6, -0.8], [1.0, 0.0, 0.0]])
    alm = gen.alm(0)
    angles = (0.0, 0.0, np.pi / 2)
    rotated = disc_alphas(sphere.rotate_alm(alm, *angles), nside, centres, thresholds)
    original = disc_alphas(alm, nside, (rotation_matrix(*angles).T @ centres.T).T, thresholds)
    for r, o in zip(rotated, original):
        np.testing.assert_allclose(r, o, atol=1e-12)


def test_patch_schemes_refuse_bad_settings():
    with pytest.raises(ValueError, match="radius"):
        patches.Patches(radius_deg=95.0)
    with pytest.raises(ValueError, match="centres need a disc radius"):
        patches.Patches(centres=((0.0, 0.0),))
    with pytest.raises(ValueError, match="latitudes"):
        patches.Patches(radius_deg=10.0, centres=((0.0, 100.0),))
    with pytest.raises(ValueError, match="patches"):
        patches.Patches(nside=3)
    with pytest.raises(ValueError, match="no patch"):
        patches.Patches(nside=1, min_fraction=1.0).layout(masks.Footprint(masks.galactic_cut(16, 30.0)))
    with pytest.raises(ValueError, match=r"discs of radius 0\.5° hold no pixel centre at Nside 32 \(pixels of "
                                         r"1\.8°\); give a larger radius_deg"):
        patches.Patches(nside=4, radius_deg=0.5).layout(masks.Footprint.full_sky(32))


@pytest.mark.parametrize("names", [("alpha",), ("D_local",), ("alpha_transported",)])
def test_a_single_statistic_can_be_measured(names):
    """One local statistic with patches, one global one without (with patches: refused, they
    would measure nothing)."""
    maps = smooth_maps(16, 6, 480.0)
    footprint = masks.Footprint.full_sky(16)
    local = "patch" in statistics.STATISTICS[names[0]].dims
    measure = partial(statistics.measure, maps, footprint, statistics.Thresholds.uniform(-1, 1, 3), statistics=names,
                      directions_nside=None)
    ds = measure(patches=patches.Patches(nside=1) if local else None)
    assert list(ds.data_vars) == list(names) and np.isfinite(ds[names[0]]).all()
    if not local:
        with pytest.raises(ValueError, match="none is local, so the patches would measure nothing"):
            measure(patches=patches.Patches(nside=1))
