"""The ``uavjax`` command line; the only place with argparse and printing."""
