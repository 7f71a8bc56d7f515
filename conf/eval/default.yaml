# Evaluation outputs of a run (metrics: docs/metrics.md). The ground-truth tolerance
# belongs to the dataset and lives in conf/dataset/*.yaml, not here.
_target_: mspr_torch.report.ExportSettings
metrics_json: metrics.json        # {"dataset": ..., "methods": ...}
pr_curves_csv: pr_curves.csv      # method, threshold, precision, recall
matches_csv: matches.csv          # method, query, reference, cost, correct; null to skip
plots: true                       # write the PNG figures below
plot_dir: plots
n_multi_scale_queries: 6          # query frames shown in the per-scale hypothesis figure
max_matrix_pixels: 1000000        # cost / ground-truth images are pooled to at most this
error_recall_statistic: both      # median | mean | both
dpi: 120
