# yaml-language-server: $schema=ensemble-config.schema.json
# A cluster run: 10,000 Planck 2018 LCDM E-mode simulations at Nside 128, streamed straight
# into the result store (no map store), on a SLURM cluster through dask-jobqueue
# (pip install ".[cluster]"; docs/cluster.md: PBS, a running scheduler, memory per step).
# Use --scheduler tcp://host:8786 for a running scheduler.
#   ensemble measure configs/cluster.yaml
generator:
  kind: lcdm
  nside: 128
  lmax: 383
  fwhm_arcmin: 60.0
  pixwin: true
  root_seed: 2026
simulate:
  store: /scratch/ensemble/lcdm-maps.zarr
  sims: {start: 0, stop: 10000}
  chunk_size: 32
measure:
  source: stream
  results: /scratch/ensemble/lcdm-results.zarr
  group: galcut-33
  thresholds: {start: -2.0, stop: 2.0, num: 33}
  mask: {kind: galactic-cut, latitude_deg: 12.7}
  directions_nside: 8
  chunk_size: 32
compute:
  scheduler: jobqueue
  jobqueue:
    cluster: SLURMCluster
    jobs: 8
    # adapt: true         # between minimum_jobs (default 1) and jobs jobs, as the waiting tasks need
    # 2 GB per worker process; a measure task of 32 Nside-128 maps needs 0.42 GB with the worker
    options: {cores: 8, processes: 8, memory: 16GB, walltime: "02:00:00"}  # interface: ib0 (the nodes' network)
