"""Reading CSV records and DAQ exports: :mod:`.sniff` (encoding, line ends, delimiter, decimal
mark, preamble, names and units rows), :mod:`.columns` (names → time and channels, units),
:mod:`.reader` (parsing with pandas, strict validation), :mod:`.record` (the result)."""
