#!/bin/bash
# wait for process $1, then run each "VARIANT TAG SEED SETTINGS..." line of file $2 in turn
while kill -0 "$1" 2>/dev/null; do sleep 20; done
while read -r v tag seed rest; do
  [ -z "$v" ] && continue
  VARIANT=$v docs/data/session39/probe.sh "$tag" "$seed" $rest
done < "$2"
