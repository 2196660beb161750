# yaml-language-server: $schema=ensemble-config.schema.json
# A laptop run: 256 SI Gaussian simulations at Nside 64 on threads.
#   ensemble run configs/laptop.yaml           # every step below at once (rerun to resume), or one by one:
#   ensemble simulate configs/laptop.yaml      # build (rerun to resume; raise sims.stop to append)
#   ensemble measure configs/laptop.yaml       # measure the store into results
#   ensemble infer configs/laptop.yaml         # p-values into laptop-results.zarr/galcut-33/inference
#   ensemble report configs/laptop.yaml        # figures and summary in laptop-results-report/galcut-33
#   ensemble query laptop-results.zarr --nu 0  # the numbers by label
generator:
  kind: gaussian-si        # gaussian-si | planted | lcdm | white-noise | striped-noise
  nside: 64
  lmax: 191
  fwhm_arcmin: 60.0
  pixwin: false
  root_seed: 2026
  spectrum: toy            # toy (dimensionless) | planck2018 (uK^2)
simulate:
  store: laptop-maps.zarr
  sims: {start: 0, stop: 256}
  chunk_size: 16
  observed:                # a planted anisotropy stands in for the sky
    kind: planted
    root_seed: 1
    params: {strength: 1.0}
    sim: 0
measure:
  source: store            # store | stream (draw sims without storing maps)
  results: laptop-results.zarr
  group: galcut-33
  thresholds: {start: -2.0, stop: 2.0, num: 33}
  mask: {kind: galactic-cut, latitude_deg: 12.7}
  directions_nside: 8
infer:
  estimator: add-one       # add-one: (k+1)/(N+1) | exact: k/N
  limits: index            # index (the paper's recipe) | quantile
  nu_range: [-2.0, 2.0]    # thresholds combined into one p-value
  beta: true               # Beta fits of alpha per threshold
report:
  # out: laptop-results-report/galcut-33   # default: <results>-report/<group>
  spectra_sims: 100        # sims in the EE power spectra (MASTER, maps from simulate.store)
  apodization_deg: 5.0
  alpha_nu: 0.0            # threshold of the alpha histogram
compute:
  scheduler: threads
