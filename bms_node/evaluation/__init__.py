"""Offline evaluation of estimators against a known true SOC (Table 7 of the paper)."""
