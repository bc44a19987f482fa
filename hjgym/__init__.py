from hjgym import dynamics, sets  # noqa
