"""The demo: the whole system on the synthetic world, with a report."""
