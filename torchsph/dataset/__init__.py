"""Surrogate training datasets in the LagrangeBench layout, from randomised torchsph runs.

    python -m torchsph.dataset dataset=dam_break_2d output.dir=DIR [key=value ...]
    python -m torchsph.dataset.check DIR/<dataset folder>

Modules: ``config`` (typed configs, distributions, the checks before any run), ``generate`` (one
member: scene config, built scene, dataset-layer parameters; the frame loop), ``batch`` (B members
as one particle system), ``pipeline`` (the job: plan, run, resume, replace blown-up seeds),
``stream`` (a batch's work files, written while it steps), ``layout`` (the files), ``merge`` (the
split files and metadata.json), ``stats`` (LagrangeBench's normalisation statistics), ``check``
(the validator). Recipes: ``conf/dataset/*.yaml``; see datasets/README.md.

The job's entry point is ``torchsph.dataset.pipeline.generate(cfg)``. The package imports none of
its modules itself, so that the checker (h5py and numpy) starts without torch.
"""
