"""Results a person can open: tables (CSV + Markdown), learning curves, boxplots, time series."""
