"""Monte Carlo encounters, outcome classification, tables and plots."""
