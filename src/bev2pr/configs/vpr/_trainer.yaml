# Stage II trainer of every configs/vpr row (paper §IV-C: 40 epochs). The run folder is
# runs/<config name>/version_<n>/ (the CLI names the logger after the row's file).
max_epochs: 40
precision: 16-mixed
log_every_n_steps: 50
