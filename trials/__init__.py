"""Crawl trials, campaigns, phase search, results and rerun recordings over any `hal` robot."""
