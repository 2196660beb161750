"""Regenerate ``planck2018_lcdm_cls.txt``: lensed ΛCDM spectra of the Planck 2018 best fit.

Run ``python -m ensemble.data.make_planck2018_cls [output]`` (needs CAMB:
``pip install ensemble[camb]``). Parameters: Planck 2018 TT,TE,EE+lowE+lensing best fit
(Planck 2018 VI, Table 2): Ω_b h² 0.022383, Ω_c h² 0.12011, 100 θ_MC 1.040909, τ 0.0543,
ln(10¹⁰ A_s) 3.0448, n_s 0.96605, one massive neutrino of 0.06 eV, N_eff 3.046,
T_CMB 2.7255 K. Output: lensed scalar D_l = l(l+1)C_l/2π in μK² for l = 2..2508.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

LMAX = 2508
LMAX_CALC = LMAX + 500  # lensing needs power beyond the output lmax
OUTPUT = Path(__file__).with_name("planck2018_lcdm_cls.txt")
PARAMETERS = {
    "ombh2": 0.022383,
    "omch2": 0.12011,
    "cosmomc_theta": 0.01040909,
    "tau": 0.0543,
    "As": float(np.exp(3.0448) * 1e-10),
    "ns": 0.96605,
    "mnu": 0.06,
    "num_massive_neutrinos": 1,
    "nnu": 3.046,
    "TCMB": 2.7255,
}


def lensed_dls() -> np.ndarray:
    """Lensed D_l ``(LMAX+1, 4)`` [TT, EE, BB, TE] in μK², rows l = 0..LMAX."""
    import camb

    p = PARAMETERS
    pars = camb.CAMBparams()
    pars.set_cosmology(ombh2=p["ombh2"], omch2=p["omch2"], cosmomc_theta=p["cosmomc_theta"], tau=p["tau"],
                       mnu=p["mnu"], num_massive_neutrinos=p["num_massive_neutrinos"], nnu=p["nnu"],
                       TCMB=p["TCMB"])
    pars.InitPower.set_params(As=p["As"], ns=p["ns"])
    pars.set_for_lmax(LMAX_CALC, lens_potential_accuracy=2)
    results = camb.get_results(pars)
    dls = results.get_lensed_scalar_cls(lmax=LMAX, CMB_unit="muK", raw_cl=False)
    return dls


def write(path: Path = OUTPUT) -> Path:
    """Compute the spectra and write them as ``L TT TE EE BB`` (D_l, μK²), l = 2..LMAX."""
    import camb

    dls = lensed_dls()
    ell = np.arange(LMAX + 1)
    table = np.column_stack([ell, dls[:, 0], dls[:, 3], dls[:, 1], dls[:, 2]])[2:]
    header = "\n".join([
        "Lensed scalar CMB spectra of the Planck 2018 TT,TE,EE+lowE+lensing best-fit LCDM model.",
        "Columns: L, then D_l = l(l+1) C_l / 2pi in uK^2 for TT TE EE BB; rows l = 2..%d." % LMAX,
        "Made by ensemble/data/make_planck2018_cls.py with CAMB %s (lmax %d, lens_potential_accuracy 2)."
        % (camb.__version__, LMAX_CALC),
        "Parameters: " + ", ".join(f"{k}={v:.10g}" for k, v in PARAMETERS.items()),
        "L TT TE EE BB",
    ])
    np.savetxt(path, table, fmt=["%d"] + ["%.6e"] * 4, header=header, comments="# ")
    return path


if __name__ == "__main__":
    print(write(Path(sys.argv[1]) if len(sys.argv) > 1 else OUTPUT))
