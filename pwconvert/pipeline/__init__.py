"""The stages of `pwconvert wrap`, one module each, in the order the data flows (docs/ARCHITECTURE.md):
load (load.py), collect (sources.py, collect.py), select (select.py, selectors.py), train (train.py, dagger.py),
export (export.py, tolerances.py), package (record.py, package.py), validate (validate.py); wrap.py runs them.
evaluate.py scores a finished bundle."""
