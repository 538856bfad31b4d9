"""Presenting a dataset: info, statistics text, HTML report, SQL queries and Rerun views."""
