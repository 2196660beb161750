# The demo (`ensemble demo [FOLDER]`): a sky with a planted anisotropy against 200 Planck 2018
# LCDM E-mode simulations (Nside 128, 1 degree, the 78% Galactic cut, 33 thresholds), streamed
# into the result store; paths are taken from the run's folder.
generator:
  kind: gaussian-si
  spectrum: planck2018
  nside: 128
  fwhm_arcmin: 60.0
  root_seed: 2026
simulate:
  store: demo-maps.zarr          # not written: the measurement streams
  sims: {start: 0, stop: 200}
  observed:
    kind: planted
    root_seed: 2027
    params: {strength: 1.0}
measure:
  source: stream
  results: demo-results.zarr
  group: galcut-33
  thresholds: {start: -2.0, stop: 2.0, num: 33}
  mask: {kind: galactic-cut, latitude_deg: 12.7}
  directions_nside: 8
  chunk_size: 16
