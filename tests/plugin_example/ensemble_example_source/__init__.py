"""An example source plug-in for ``ensemble``: a component-separation pipeline 'toy' whose files
follow the Planck PR3 layout (``COM_CMB_IQU-toy_*_R3.0*_full.fits``, ``dx12_v3_toy_*_raw.fits``).

Registered in ``pyproject.toml`` under ``[project.entry-points."ensemble.sources"]``.
"""

from ensemble.planck import PlanckSource


class ToyPipelineSource(PlanckSource):
    """The 'toy' pipeline: everything but the name is inherited."""

    name = "toy-pipeline"
    pipeline = "toy"
    description = "example plug-in: a Planck-layout pipeline named 'toy'"
