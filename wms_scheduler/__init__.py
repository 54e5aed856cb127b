"""The WMS: task queues (eq 10), reward (eq 11), observation and action codecs, policies."""
