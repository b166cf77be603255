run: {}
