"""The minimal reference pipeline of `bench_ensemble.py`: generating and measuring SI maps with
nothing of the project around the kernel. Simulation i draws its alms with numpy from
``default_rng([seed, i])``; ducc0 ``synthesis`` and ``synthesis_deriv1`` (lmax 383,
nthreads=1) write u, ∂θu and ∂φu/sinθ into one float32 block ``(chunk, 3, npix)`` per chunk;
the project's fused kernel (``ensemble.kernels.fused_batch_tensors``) measures the block and α,
D and the axis come from its sums. Chunks run on Python threads; results stay in memory. With
``--store``, the maps are read from a map store by position with zarr instead.

    python benchmarks/minimal.py [--nsim 64] [--chunk 32] [--threads 2] [--store maps.zarr]
"""

from __future__ import annotations

import argparse
from concurrent.futures import ThreadPoolExecutor

import ducc0
import numpy as np
import zarr

from ensemble import kernels, masks, spectra, statistics

NSIDE, LMAX, SEED = 128, 383, 2026
SPECTRUM = {"nside": NSIDE, "lmax": LMAX, "fwhm_arcmin": 60.0, "pixwin": True, "root_seed": SEED}
"""The ``lcdm`` generator of the benchmark's configs (the model spectrum is taken from it)."""


def setup() -> tuple[np.ndarray, masks.Footprint, statistics.Thresholds]:
    """The model C_l (beam and pixel window included), the |b| > 12.7° footprint, 33 thresholds."""
    footprint = masks.Footprint(masks.galactic_cut(NSIDE, 12.7), name="|b|>12.7")
    return spectra.lcdm(**SPECTRUM).model_cl, footprint, statistics.Thresholds.uniform(-2, 2, 33)


class Minimal:
    """Alms → maps → fused kernel → α, D for chunks of simulation ids."""

    def __init__(self, cl: np.ndarray, footprint, thresholds, seed: int = SEED, store: str | None = None):
        ls = np.concatenate([np.arange(m, LMAX + 1) for m in range(LMAX + 1)])
        self.amp = np.sqrt(cl[ls] / 2)
        self.amp[:LMAX + 1] *= np.sqrt(2)  # m = 0 is real
        self.seed = seed
        self.geometry = ducc0.healpix.Healpix_Base(NSIDE, "RING").sht_info()
        self.kernel_args = statistics.kernel_arguments(footprint, thresholds)
        self.store = None if store is None else zarr.open_array(f"{store}/maps", mode="r")

    def alm(self, sim: int) -> np.ndarray:
        """Alms ``(1, nalm)`` complex128 of simulation ``sim``, ⟨|a_lm|²⟩ = C_l."""
        z = np.random.default_rng([self.seed, sim]).standard_normal((2, self.amp.size))
        alm = (z[0] + 1j * z[1]) * self.amp
        alm[:LMAX + 1] = z[0, :LMAX + 1] * self.amp[:LMAX + 1]
        return alm[None]

    def maps(self, sims) -> np.ndarray:
        """u, ∂θu, ∂φu/sinθ of ``sims`` (a range): float32 ``(n, 3, npix)``."""
        if self.store is not None:
            return self.store[sims.start:sims.stop]
        out = np.empty((len(sims), 3, 12 * NSIDE**2), dtype=np.float32)
        for k, sim in enumerate(sims):
            alm = self.alm(sim)
            out[k, 0] = ducc0.sht.synthesis(alm=alm, lmax=LMAX, spin=0, nthreads=1, **self.geometry)[0]
            out[k, 1:] = ducc0.sht.synthesis_deriv1(alm=alm, lmax=LMAX, nthreads=1, **self.geometry)
        return out

    def measure(self, sims) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """α ``(n, nnu)``, D ``(n,)`` and the preferred axis ``(n, 3)`` of ``sims``."""
        tensor, _, dtensor, *_ = kernels.fused_batch_tensors(self.maps(sims), *self.kernel_args)
        d, axis = kernels.d_statistic(kernels.d_matrix(dtensor))
        return kernels.alpha_from_tensor(tensor), d, axis

    def run(self, nsim: int, chunk: int, threads: int = 2) -> tuple[np.ndarray, np.ndarray]:
        """α and D of sims 0..nsim-1, ``chunk`` sims per task on ``threads`` threads."""
        chunks = [range(lo, min(lo + chunk, nsim)) for lo in range(0, nsim, chunk)]
        with ThreadPoolExecutor(threads) as pool:
            parts = list(pool.map(self.measure, chunks))
        return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--nsim", type=int, default=64)
    parser.add_argument("--chunk", type=int, default=32)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--store", help="map store to read the maps of sims 0..nsim-1 from")
    args = parser.parse_args()
    alpha, d = Minimal(*setup(), store=args.store).run(args.nsim, args.chunk, args.threads)
    print(f"{args.nsim} sims: median alpha(nu=0) {np.median(alpha[:, alpha.shape[1] // 2]):.4f}, "
          f"median D {np.median(d):.4f}")


if __name__ == "__main__":
    main()
