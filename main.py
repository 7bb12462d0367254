"""lirafusion command line: `python main.py [serve|render|desktop|simulate|train|queue|eval|detect|report] ...`."""

from commands import main

if __name__ == "__main__":
    raise SystemExit(main())
