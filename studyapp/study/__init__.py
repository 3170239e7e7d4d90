"""The study layer: the headless operations the CLI and the TUI are faces over; every change goes through the
audited store. One module per idea (import the one you need):

- ``handle``: an open study (folder, store, frozen protocol) and the actor of a change;
- ``location``: where the store lives (study.db, or a PostgreSQL database named by store.url);
- ``folders``: creating, joining and opening study folders, and the frozen protocol file's integrity;
- ``participants``: enrolment, the list, withdrawal;
- ``schedule``: the frozen schedule as typed rows;
- ``attempts``: an attempt's life-cycle (opened with its lock, concluded, interrupted, recovered);
- ``locks``: the attempt locks (flock files for SQLite, advisory locks for PostgreSQL);
- ``outcomes``: outcome entry and audited corrections;
- ``rows``: a study's rows by id, refused with a clear message when they are not this study's.
"""
