# yaml-language-server: $schema=ensemble-config.schema.json
# The real-data path on synthetic files in the Planck layouts (docs/sources.md):
#   ensemble lookalikes lookalikes --nside 128 --nsims 12 --missing-cmb 5
#   ensemble ingest configs/lookalike_demo.yaml      # rerun to resume
#   ensemble measure configs/lookalike_demo.yaml
#   (or: ensemble run configs/lookalike_demo.yaml: ingest, measure, infer, spectra, report)
source:
  name: smica              # any name of `ensemble sources`; other keys: the source's options
  data_dir: lookalikes
ingest:
  sims: all                # all | {start: 0, stop: 12} | [0, 1, 2, ...]
  preparation: {nside_out: 32, fwhm_out_arcmin: 60.0, niter: 3}
  stores:                  # one map store per kind: cmb+noise (CMB k + noise k), cmb, noise
    cmb+noise: lookalike-maps.zarr
    noise: lookalike-noise.zarr
  skip_bad_files: false
measure:
  source: store            # the cmb+noise store (default with an ingest section)
  results: lookalike-results.zarr
  group: galcut-21
  thresholds: {start: -2.0, stop: 2.0, num: 21}
  mask: {kind: galactic-cut, latitude_deg: 12.7}
  directions_nside: 4
  chunk_size: 4
compute:
  scheduler: threads
