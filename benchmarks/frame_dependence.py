"""How much α depends on the frame it is summed in: the spread of α(ν) of one SI map under
rotations of the sky, against the scatter of α between simulations.

The paper's α sums the tensors of every pixel in its own (e_θ, e_φ) frame; rotating the sky
(an exact alm rotation) moves the structures to other frames and changes α. Rotations about
the polar axis leave the frames unchanged: the spread under them is pixelisation alone. The
transported α of a disc (every tensor parallel-transported to the disc centre) should follow
the rotation (disc centred at n in the rotated sky against the disc at R⁻¹n in the original)
up to that pixelisation; the untransported α of the same disc need not.

    python benchmarks/frame_dependence.py [--nside 128] [--nsims 20] [--rotations 10]
"""

from __future__ import annotations

import argparse

import numpy as np

from ensemble import masks, patches, spectra, sphere, statistics
from machine import describe


def rotation_matrix(psi: float, theta: float, phi: float) -> np.ndarray:
    """The rotation of :func:`ensemble.sphere.rotate_alm` (ZYZ, active)."""
    def rz(a):
        return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])

    def ry(a):
        return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])

    return rz(phi) @ ry(theta) @ rz(psi)


def disc_scheme(centres: np.ndarray, radius: float) -> patches.Patches:
    lon = np.degrees(np.arctan2(centres[:, 1], centres[:, 0])) % 360
    lat = np.degrees(np.arcsin(np.clip(centres[:, 2], -1, 1)))
    return patches.Patches(radius_deg=radius, centres=tuple(zip(lon, lat)), min_fraction=0.0)


def measure(alm, nside, footprints, thresholds, centres, radius):
    """α(ν = 0) of the whole footprints and (untransported, transported) of the discs."""
    maps = sphere.synthesis_with_derivatives(alm, nside)
    out = {name: statistics.measure(maps, fp, thresholds, statistics=("alpha",), directions_nside=None)
           .alpha.sel(nu=0.0, method="nearest").item() for name, fp in footprints.items()}
    local = statistics.measure(maps, footprints["full sky"], thresholds, patches=disc_scheme(centres, radius),
                               statistics=("alpha_local", "alpha_transported"), directions_nside=None)
    for name in ("alpha_local", "alpha_transported"):
        out[name] = local[name].sel(nu=0.0, method="nearest").values
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--nside", type=int, default=128)
    parser.add_argument("--nsims", type=int, default=20)
    parser.add_argument("--rotations", type=int, default=10)
    parser.add_argument("--radius", type=float, default=45.0)
    args = parser.parse_args()
    print(describe())
    nside = args.nside
    gen = spectra.lcdm_e_generator(nside=nside, fwhm_arcmin=60.0, root_seed=3)
    footprints = {"full sky": masks.Footprint.full_sky(nside),
                  "|b| > 12.7": masks.Footprint(masks.galactic_cut(nside, 12.7))}
    thresholds = statistics.Thresholds.uniform(-2, 2, 33)
    rng = np.random.default_rng(1)
    centres = rng.normal(size=(6, 3))
    centres /= np.linalg.norm(centres, axis=1)[:, None]
    keys = (*footprints, "alpha_local", "alpha_transported")
    spread = {kind: {k: [] for k in keys} for kind in ("polar axis", "random")}
    between = {k: [] for k in keys}
    for sim in range(args.nsims):
        alm = gen.alm(sim)
        base = measure(alm, nside, footprints, thresholds, centres, args.radius)
        for k in keys:
            between[k].append(base[k])
        for kind in spread:
            values = {k: [] for k in keys}
            for _ in range(args.rotations):
                if kind == "polar axis":
                    angles = (0.0, 0.0, rng.uniform(0, 2 * np.pi))
                else:
                    angles = (rng.uniform(0, 2 * np.pi), np.arccos(rng.uniform(-1, 1)), rng.uniform(0, 2 * np.pi))
                moved = (rotation_matrix(*angles) @ centres.T).T  # the discs follow the sky
                rotated = measure(sphere.rotate_alm(alm, *angles), nside, footprints, thresholds, moved, args.radius)
                for k in keys:
                    values[k].append(rotated[k])
            for k in keys:
                spread[kind][k].append(np.std(values[k], axis=0))
    print(f"alpha(nu = 0), Nside {nside}, 1 deg FWHM LCDM E maps, {args.nsims} sims x {args.rotations} rotations; "
          f"discs of {args.radius:g} deg following the rotation")
    print(f"{'alpha':<36}{'std under random rotations':>28}{'under polar-axis rotations':>28}"
          f"{'std between sims':>20}{'ratio random/sims':>20}")
    for k in keys:
        label = {"alpha_local": "disc, untransported (local frames)", "alpha_transported": "disc, transported"}.get(
            k, f"paper's alpha, {k}")
        rand, polar = np.mean(spread["random"][k]), np.mean(spread["polar axis"][k])
        sims = np.mean(np.std(between[k], axis=0))
        print(f"{label:<36}{rand:>28.2e}{polar:>28.2e}{sims:>20.2e}{rand / sims:>20.2f}")


if __name__ == "__main__":
    main()
