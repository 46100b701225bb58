"""Analysis of runs and sweeps: loaders, notebooks and the ablation report (see the open issue on sweeps)."""
