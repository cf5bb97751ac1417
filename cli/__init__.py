"""ipmap's command line: a thin click layer over the library's config objects."""
