"""The experimenter's terminal app (Textual): a face over the headless study operations the CLI uses too."""
