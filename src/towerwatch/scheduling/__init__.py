"""Scheduling: the APScheduler of the daemon, its jobs registered in one function (`jobs`)."""

from towerwatch.scheduling.jobs import build_scheduler, next_runs, retention_job

__all__ = ["build_scheduler", "next_runs", "retention_job"]
