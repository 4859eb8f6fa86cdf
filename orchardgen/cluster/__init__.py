"""Running orchardgen on a SLURM cluster: the resources a job asks for (:mod:`.resources`, checked before anything
is submitted), the scheduler's commands (:mod:`.scheduler`: sbatch, squeue, sacct, scontrol) and what a job runs
(:mod:`.job`: an orchardgen command that is requeued when it stops on SIGTERM with status 75).
docs/cluster.md is the user's guide."""
