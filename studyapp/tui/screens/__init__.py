"""One screen per concern; each has its styles in a .tcss file beside it."""
