"""The algorithms: pure, typed functions, one package per stage. Arrays in, arrays out."""
