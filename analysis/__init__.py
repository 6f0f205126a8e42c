"""Analysis of vlmplan's records: the summary (MLflow -> one row per scenario and planner), the
study's statistics, tables, figures and observations, and the notebooks that rerun them.

``python -m analysis summary | report | observations`` (docs/analysis.md)."""
