"""The lab beside the product: studies, their scripts and their results (not in the wheel)."""
