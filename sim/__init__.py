"""Whole runs, one subpackage per job: scenario, engine, results, record, net, study, bench; demo and the CLI on top.

The layers and what may import what: ``docs/architecture.md``.
"""
