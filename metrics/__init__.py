"""MD-NEX metric rules: SR, SPL, Collision Rate and the infractions behind them."""
