"""The job queue and the process that runs jobs.

`worker.store` is the job store (standard library + database driver only; the service uses
it); `worker.supervisor` claims jobs and runs each in a child process (`worker.child`).
Importing `worker` itself imports nothing else.
"""

__all__: list[str] = []
