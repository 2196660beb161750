# yaml-language-server: $schema=ensemble-config.schema.json
# The paper's analysis of Planck PR3 COMMANDER E modes: the data against 300 FFP10 CMB+noise
# simulations (CMB k + noise k), and D of the 300 noise-only simulations; Nside 128, 1 degree,
# the common polarization mask (f_sky 0.78), 33 thresholds in [-2, 2].
#   export PLANCK_PR3=/data/planck/pr3          # COM_CMB_IQU-commander_2048_R3.0*_full.fits, the masks
#   export PLANCK_FFP10=/data/planck/ffp10/commander  # dx12_v3_commander_{cmb,noise}_mc_{k:05d}_raw.fits
#   ensemble config check configs/planck_pr3_commander.yaml
#   ensemble run configs/planck_pr3_commander.yaml --scheduler processes   # rerun to resume
source:
  name: commander
  data_dir: ${PLANCK_PR3}
  sims_dir: ${PLANCK_FFP10}
ingest:
  sims: {start: 0, stop: 300}
  preparation: {nside_out: 128, fwhm_out_arcmin: 60.0, niter: 3}
  stores:
    cmb+noise: commander-maps.zarr
    noise: commander-noise.zarr
measure:
  source: store                    # the cmb+noise store
  noise_store: commander-noise.zarr   # measured alike into group common-mask-33-noise
  results: commander-results.zarr
  group: common-mask-33
  thresholds: {start: -2.0, stop: 2.0, num: 33}
  mask: {kind: fits, path: "${PLANCK_PR3}/COM_Mask_CMB-common-Mask-Pol_2048_R3.00.fits"}
  directions_nside: 8
  chunk_size: 16
infer: {estimator: add-one, limits: index, nu_range: [-2.0, 2.0], beta: true}
report: {spectra_sims: 100, apodization_deg: 5.0, alpha_nu: 0.0}
compute:
  scheduler: processes             # ~3 GB per worker at Nside 2048 (one simulation per task)
  n_workers: 2
  threads_per_worker: 1
