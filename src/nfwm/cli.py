def main(argv=None):
    raise SystemExit("nfwm: the command line is not built yet")
