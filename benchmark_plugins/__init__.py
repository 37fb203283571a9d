"""qwc's built-in benchmark plugins (installed as ``qwc.benchmark_plugins``): push2d, Meta-World, LIBERO.

Each is a package with a ``plugin.py`` registered through the ``qwc`` entry-point group like a third-party benchmark;
frames.py and training.py are helpers the built-in benchmarks and their training scripts share."""
