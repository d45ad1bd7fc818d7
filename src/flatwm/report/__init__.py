"""Reports over run directories: statistics now; tables, plots and pages with the report issue."""
