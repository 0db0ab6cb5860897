"""Analysis of recorded outcomes (summaries, correlations): below the renderers of
`evalharness.report`, above `record` and `stats`. Data flows one way: record -> analysis/stats ->
report."""
