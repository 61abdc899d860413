"""The application: the job (built and validated once), the command lines, reports, plots,
the 3D view and training."""
