# Generated package marker (scripts/gen_stubs.py). Do not edit.
