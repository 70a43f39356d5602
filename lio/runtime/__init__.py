"""Speed machinery and process plumbing, behind the stages: the bag read and plots in helper
processes, shared memory, allocator and garbage-collector settings, threads, warm-up,
signals and the run's stop flag and timers.
"""
