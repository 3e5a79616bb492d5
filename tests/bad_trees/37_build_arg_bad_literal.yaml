name: t
root:
  sequence:
    children:
      - subtree: {file: parts/retry_arg.yaml, args: {attempts: three}}
      - subtree: {file: parts/retry_bad_default.yaml}
