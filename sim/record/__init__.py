"""Recording with rerun: drawing, offline conversion and the live recorder of a networked run."""
