"""What the app starts with unless told otherwise. Imports nothing, so the command line reads these
without loading the app (`main.py --help` stays fast)."""

DEFAULT_HOST = "127.0.0.1"  # this machine only: viser's own default is every interface
DEFAULT_PORT = 8080
MAX_PORT = 65535  # the highest TCP port
DEFAULT_PRESET = "lite"  # the preset that runs interactively on 2 cores (docs/design.md §2)
