"""The model zoo: the trained models the app, `detect` and the report answer with (docs/design.md §1 "Variants").

    variants.py  the `Variant` tables, and `variant_of`: the one rule for which variant a checkpoint is
    store.py     the zoo's folders (assets/zoo/<variant>/, seed<k>/): which checkpoint backs a variant, publish
    schedule.py  how each variant is trained: the zoo's schedule, the paper's recipes, the commands
    queue.py     the training queue and convergence study (`main.py queue`: --status, --pause, --resume)
    costs.py     what a run costs in core-minutes: measured from its training log, or estimated
    report.py    the paper's tables over every zoo model (`main.py report`)
"""
