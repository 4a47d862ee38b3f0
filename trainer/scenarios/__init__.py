"""Scenarios, one file each behind one small interface."""
