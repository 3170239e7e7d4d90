"""`python -m studyapp ...`: the CLI under this interpreter (the terminal app runs its jobs this way)."""

from studyapp.cli import main

raise SystemExit(main())
