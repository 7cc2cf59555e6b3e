"""The operator's programs: the handle entry point, the live bridge and the browser console."""
