"""The job layer: what one training or evaluation job does (specs), runs it (training, evaluation) and
runs many (the local and Ray backends), with the results folder's layout, the YAML settings, the
learning-rate schedules and the defences as JSON data. It imports nothing of the layers above
(analysis, figures, studies)."""
