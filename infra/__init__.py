"""shapdrive's infrastructure: atomic files, ids, URIs, seeds, threads, executors and
package versions. Every stage (recorder, analyzer, service) may import it; it imports
none of them (``tests/test_layering.py``)."""
