# yaml-language-server: $schema=ensemble-config.schema.json
# SMICA PR3 and its FFP10 simulations, prepared to Nside 128 at 60' (METHOD.md section 1):
#   ensemble ingest configs/planck_smica.yaml --scheduler processes   # rerun to resume
#   ensemble measure configs/planck_smica.yaml
source:
  name: smica
  data_dir: /data/planck/pr3             # COM_CMB_IQU-smica_2048_R3.00_full.fits (beam from its BEAMTF HDU)
  sims_dir: /data/planck/ffp10/smica     # dx12_v3_smica_{cmb,noise}_mc_{k:05d}_raw.fits
ingest:
  sims: {start: 0, stop: 1000}           # CMB 00970 is not in FFP10: recorded in unavailable_sims
  preparation: {nside_out: 128, fwhm_out_arcmin: 60.0, niter: 3}
  stores:
    cmb+noise: smica-maps.zarr
    cmb: smica-cmb.zarr                  # for gamma
    noise: smica-noise.zarr              # for the noise-only D test
  skip_bad_files: false
measure:
  source: store                          # the cmb+noise store
  results: smica-results.zarr
  group: common-mask-33
  thresholds: {start: -2.0, stop: 2.0, num: 33}
  mask: {kind: file, path: common-mask-128.npy}
  directions_nside: 8
  chunk_size: 16
compute:
  scheduler: processes                   # ~3 GB per worker at Nside 2048 (one simulation per task)
  n_workers: 2
  threads_per_worker: 1
