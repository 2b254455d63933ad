"""What people read: prototype pictures (views.py, pictures.py), the model card (card.py), the report (report.py),
and `pwconvert explain` (local.py)."""
