"""online_lmn's DBC (vehicle_dynamics.dbc) and signal maps (maps/): data files, installed as the package
online_lmn.dbc so that importlib.resources finds them in a wheel and in an editable install alike."""
