"""Log formats: recordings from bus logs (candump ``-L``)."""
