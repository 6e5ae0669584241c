"""The exit statuses of the ``bridgeid`` commands, one table (also ``docs/exit-status.md``).

A status names the kind of failure so that a supervisor (systemd, a shell script) can tell a
site file to fix from a full disk to clear or a process to restart. Every fatal error of the live
path (``live``, ``demo``, ``pipeline``, ``acquire``) ends the whole process tree with one of these
and one line on stderr naming the cause and what to do.
"""

from __future__ import annotations

OK = 0
#: the run ended, but not every passage was identified or a device delivered nothing
INCOMPLETE = 1
#: bad configuration or input (site file, command line, data file); nothing was started
CONFIG = 2
#: ``acquire``: no pipeline subscribed within ``--wait-subscriber`` s
NO_SUBSCRIBER = 3
#: the log cannot be written: its folder cannot be made or written, the disk is full, or free
#: space fell below ``[logging] min_free_bytes`` (the log written so far is closed and valid)
LOG_NOT_WRITABLE = 4
#: the other process of the pair is gone: the pipeline child died or stopped answering, or
#: the child's parent died
PROCESS_LOST = 5
#: stopped by signal N (SIGTERM, SIGINT): 128 + N
SIGNAL_BASE = 128

#: status -> what it means (the table of ``docs/exit-status.md``)
EXIT_STATUSES: dict[int, str] = {
    OK: "every passage identified; the logs closed",
    INCOMPLETE: "the run ended, but a passage was not identified or a device delivered no "
                "valid sample",
    CONFIG: "bad configuration or input (site file, command line, data file); nothing started",
    NO_SUBSCRIBER: "acquire: no pipeline subscribed within --wait-subscriber s",
    LOG_NOT_WRITABLE: "the log cannot be written (folder not creatable or writable, disk "
                      "full, free space below [logging] min_free_bytes); what was logged is "
                      "closed and readable",
    PROCESS_LOST: "the pipeline child died or stopped answering, or its parent died",
}
