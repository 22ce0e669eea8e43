import json, glob, os
D = os.path.dirname(os.path.abspath(__file__))
for f in sorted(glob.glob(f"{D}/eval-*-ours-s7100.json")):
    d = json.load(open(f))
    print(f.split('/')[-1], 'succ', d['success'], 'reach', d['reach'], 'avoid', d['avoid'],
          'path %.2f +- %.2f' % (d['path_length_mean'], d['path_length_std']), 'reach_first', d['reach_first'])
