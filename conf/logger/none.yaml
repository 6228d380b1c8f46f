# No logger: the run dir's metrics.csv, episodes.csv, figures and summary.json only.
backend: none
