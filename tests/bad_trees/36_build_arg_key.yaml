name: t
blackboard: {n: 3}
root:
  subtree: {file: parts/retry_arg.yaml, args: {attempts: "{n}"}}
