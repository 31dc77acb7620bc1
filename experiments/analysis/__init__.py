"""The analysis layer: pure functions of evaluation records and saved results (pooling over seeds,
cross-seed comparisons, Table 1 rows, the multi-agent metrics) and the one Markdown and percent
formatter. It runs no job and imports only the job layer's data types below it."""
